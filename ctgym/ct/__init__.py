"""The CT core: projector pair, measurement physics, reconstruction, segmentation, scoring."""

from ctgym.ct.projector import Projector, back_project, forward_project

__all__ = [
    "Projector",
    "back_project",
    "forward_project",
]
