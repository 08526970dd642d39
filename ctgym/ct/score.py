"""The L0 absorption score of poses (paper, "Score update").

A pose's score is the number of detector pixels its view of the segmented volume (the highly
absorbing parts only) touches: the L0 norm of the forward projection of the segmentation with
the pose's calibrated geometry. It grows with the projected area of the absorbers, so a plate
seen head-on scores higher than seen edge-on. All poses are projected in one batched call.
"""

from __future__ import annotations

import numpy as np
import torch

from ctgym.ct.projector import forward_project
from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["L0_RELATIVE_TOLERANCE", "l0_scores"]

L0_RELATIVE_TOLERANCE = 1e-5
"""A pixel counts when its line integral exceeds this fraction of the integral through one voxel
of the segmentation's largest value (``max |value| * smallest voxel edge``). Rays missing every
segmented voxel give exact zeros (bilinear weights times zeros); float32 round-off of the
weights at a voxel footprint's edge stays around 1e-7 of a voxel, real crossings far above."""


def l0_scores(segmented, vol_geom: VolumeGeometry, geom: ConeBeamGeometry) -> np.ndarray:
    """L0 scores of ``V`` poses: non-zero pixels of the segmentation's projection, per view.

    Args:
        segmented: ``(nz, ny, nx)`` float32 tensor (``Segmentation.volume``; a ``Segmentation``
            is accepted too), zero outside the absorbing parts, on any device.
        vol_geom: its grid.
        geom: the poses' (calibrated) geometries, ``V`` views.

    Returns:
        ``(V,)`` int64 pixel counts (0 for every view of an empty segmentation).
    """
    volume = getattr(segmented, "volume", segmented)
    if not isinstance(volume, torch.Tensor):
        raise GeometryError(f"segmented must be a torch.Tensor or a Segmentation, got {type(segmented).__name__}")
    if not isinstance(geom, ConeBeamGeometry):
        raise GeometryError(f"geom must be a ConeBeamGeometry, got {type(geom).__name__}")
    top = float(volume.detach().abs().max()) if volume.numel() else 0.0
    if top == 0.0:
        return np.zeros(geom.n_views, dtype=np.int64)
    tol = L0_RELATIVE_TOLERANCE * top * min(vol_geom.voxel_size)
    proj = forward_project(volume.detach(), vol_geom, geom)  # (V, rows, cols)
    return (proj.abs() > tol).sum(dim=(1, 2)).cpu().numpy().astype(np.int64)
