"""The L0 absorption score of poses (paper, "Score update").

A pose's score is the number of detector pixels its view of the segmented volume (the highly
absorbing parts only) touches: the L0 norm of the forward projection of the segmentation with
the pose's calibrated geometry. It grows with the projected area of the absorbers, so a plate
seen head-on scores higher than seen edge-on. All poses are projected in one batched call.

Segmentations are sparse, so the volume is first cropped to the smallest box, symmetric about
the grid centre (so voxel centres stay where they were), that keeps every non-zero voxel and a
margin of one zero voxel. Joseph's method takes the volume as zero outside its grid with the
same linear fall-off a zero voxel gives, so the projection is unchanged (up to float32
summation order) and far fewer slices are sampled.
"""

from __future__ import annotations

import numpy as np
import torch

from ctgym.ct.projector import forward_project
from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["L0_RELATIVE_TOLERANCE", "l0_counts", "l0_scores"]

L0_RELATIVE_TOLERANCE = 1e-5
"""A pixel counts when its line integral exceeds this fraction of the integral through one voxel
of the segmentation's largest value (``max |value| * smallest voxel edge``). Rays missing every
segmented voxel give exact zeros (bilinear weights times zeros); float32 round-off of the
weights at a voxel footprint's edge stays around 1e-7 of a voxel, real crossings far above."""


def _crop_symmetric(volume: torch.Tensor, vol_geom: VolumeGeometry) -> tuple[torch.Tensor, VolumeGeometry]:
    """Drop the same number of all-zero slices from both ends of each axis, keeping one zero
    slice beyond the outermost non-zero voxel (``volume`` has a non-zero voxel)."""
    nz = torch.nonzero(volume)  # (N, 3) (k, j, i)
    lo = nz.min(dim=0).values.tolist()
    hi = nz.max(dim=0).values.tolist()
    cut = [max(0, min(a, n - 1 - b) - 1) for a, b, n in zip(lo, hi, volume.shape, strict=True)]
    cropped = volume[tuple(slice(c, n - c) for c, n in zip(cut, volume.shape, strict=True))]
    return cropped.contiguous(), VolumeGeometry(tuple(cropped.shape), vol_geom.voxel_size)


def l0_scores(segmented, vol_geom: VolumeGeometry, geom: ConeBeamGeometry, *, crop: bool = True) -> np.ndarray:
    """L0 scores of ``V`` poses: non-zero pixels of the segmentation's projection, per view.

    Args:
        segmented: ``(nz, ny, nx)`` float32 tensor (``Segmentation.volume``; a ``Segmentation``
            is accepted too), zero outside the absorbing parts, on any device.
        vol_geom: its grid.
        geom: the poses' (calibrated) geometries, ``V`` views.
        crop: project only the symmetric box around the non-zero voxels (same result, faster).

    Returns:
        ``(V,)`` int64 pixel counts (0 for every view of an empty segmentation).
    """
    volume = getattr(segmented, "volume", segmented)
    if not isinstance(volume, torch.Tensor):
        raise GeometryError(f"segmented must be a torch.Tensor or a Segmentation, got {type(segmented).__name__}")
    if not isinstance(geom, ConeBeamGeometry):
        raise GeometryError(f"geom must be a ConeBeamGeometry, got {type(geom).__name__}")
    if tuple(volume.shape) != vol_geom.shape:
        raise GeometryError(f"segmented has shape {tuple(volume.shape)}, vol_geom {vol_geom.shape}")
    volume = volume.detach()
    tol = _count_tolerance(volume, vol_geom)
    if tol is None:
        return np.zeros(geom.n_views, dtype=np.int64)
    cropped, cropped_geom = _crop_symmetric(volume, vol_geom) if crop else (volume, vol_geom)
    return _count(forward_project(cropped, cropped_geom, geom), tol)


def l0_counts(projection: torch.Tensor, segmented: torch.Tensor, vol_geom: VolumeGeometry) -> np.ndarray:
    """L0 scores from a projection already made: ``projection`` ``(V, rows, cols)``, the line
    integrals of ``segmented`` (``(nz, ny, nx)`` on ``vol_geom``) by any projector of the poses
    (the loop solver's, which has its matrices planned, or :func:`l0_scores`'); ``(V,)`` int64."""
    tol = _count_tolerance(segmented.detach(), vol_geom)
    if tol is None:
        return np.zeros(projection.shape[0], dtype=np.int64)
    return _count(projection, tol)


def _count_tolerance(segmented: torch.Tensor, vol_geom: VolumeGeometry) -> float | None:
    """The line integral above which a detector pixel counts: ``L0_RELATIVE_TOLERANCE``
    of the segmentation's largest value over the smallest voxel side; ``None`` for an empty one."""
    top = float(segmented.abs().max()) if segmented.numel() else 0.0
    return None if top == 0.0 else L0_RELATIVE_TOLERANCE * top * min(vol_geom.voxel_size)


def _count(projection: torch.Tensor, tol: float) -> np.ndarray:
    """``(V,)`` int64: the pixels of each view of ``projection`` above ``tol``."""
    return (projection.abs() > tol).sum(dim=(1, 2)).cpu().numpy().astype(np.int64)
