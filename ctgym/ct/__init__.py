"""The CT core: projector pair, measurement physics, reconstruction, segmentation, scoring."""

from ctgym.ct.projector import Projector, back_project, forward_project
from ctgym.ct.reconstruct import cg, reconstruct, sirt, tikhonov_scale

__all__ = [
    "Projector",
    "back_project",
    "cg",
    "forward_project",
    "reconstruct",
    "sirt",
    "tikhonov_scale",
]
