"""The CT core: projector pair, measurement physics, reconstruction, segmentation, scoring."""
