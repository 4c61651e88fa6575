"""scatter-recon pipelines: one module per stage, plus the library they share."""

__version__ = "0.1.0"
