"""The `scatter-recon` command line: a click group, shared options, one rich console. Nothing else."""
