"""File formats: images, PLY, depth maps."""
