"""Trainable scene models (`--model`): the interface (`base`), one module per model with its spec, the
registry of specs, and the Gaussians' density control."""
