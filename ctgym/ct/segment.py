"""Segmentation of the highly absorbing parts of a reconstruction (paper, "Volume segmentation").

The threshold is set from the two parts every scan contains, read from the current
reconstruction at their known locations:

* the holder's value ``h``: the median over the holder body (``sample.holder_mask`` without the
  calibration spheres, which are kept one voxel clear of it);
* the spheres' value ``c``: the mean over the spheres of the voxel nearest each centre
  (``sample.sphere_centres_mm``; spheres outside the grid are skipped).

The search interval runs from ``lower = h + (upper - h) / 4`` (the first quartile of
``[h, upper]``) up to ``upper = max(c, max over sample.sample_mask)``, so a sample brighter than
the spheres, or one without any absorber, still gets a sensible threshold. ``n_thresholds``
equally spaced thresholds are tried from ``upper`` down to ``lower``; the first one that segments
at least ``min_fraction`` of all voxels (the paper's 0.0005 %, at least one voxel) is chosen,
else ``lower``. A voxel is segmented when its value is strictly above the threshold and it lies
outside the holder region dilated by one voxel (26-neighbourhood): the holder and its spheres
are blacked out so the calibration spheres are never treated as something to avoid.

Everything runs in torch on the volume's device; the masks of a sample on a grid can be built
once with :func:`segmentation_regions` and passed in, as the acquisition loop segments the same
grid every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ctgym.errors import GeometryError
from ctgym.geometry import VolumeGeometry

__all__ = ["Segmentation", "SegmentationRegions", "segment", "segmentation_regions"]


@dataclass(frozen=True)
class SegmentationRegions:
    """The masks :func:`segment` reads, on one grid and device.

    Attributes:
        holder_body: ``(nz, ny, nx)`` bool, holder voxels at least one voxel from a sphere.
        sphere_voxels: ``(S, 3)`` int64 ``(k, j, i)`` indices of the voxel nearest each sphere
            centre inside the grid.
        sample_region: ``(nz, ny, nx)`` bool, the sample proper.
        blackout: ``(nz, ny, nx)`` bool, the holder (spheres included) dilated by one voxel.
    """

    holder_body: torch.Tensor
    sphere_voxels: torch.Tensor
    sample_region: torch.Tensor
    blackout: torch.Tensor


@dataclass(frozen=True)
class Segmentation:
    """The result of :func:`segment`.

    Attributes:
        volume: ``(nz, ny, nx)`` tensor like the input: the values above ``threshold`` outside
            the blacked-out holder, 0 elsewhere.
        threshold: the chosen threshold (volume units, e.g. 1/mm).
        n_voxels: voxels segmented.
        holder_value, sphere_value, upper, lower: the quantities the threshold came from
            (``sphere_value`` is NaN when no sphere centre lies in the grid).
    """

    volume: torch.Tensor
    threshold: float
    n_voxels: int
    holder_value: float
    sphere_value: float
    upper: float
    lower: float


def _dilate(mask: torch.Tensor) -> torch.Tensor:
    """One-voxel (26-neighbourhood) dilation of a ``(nz, ny, nx)`` bool mask."""
    x = mask.to(torch.float32)[None, None]  # (1, 1, nz, ny, nx)
    return F.max_pool3d(x, kernel_size=3, stride=1, padding=1)[0, 0] > 0


def _ball_mask(vol_geom: VolumeGeometry, centres_mm: np.ndarray, radius_mm: float) -> np.ndarray:
    """``(nz, ny, nx)`` bool: voxel centres within ``radius_mm`` of any centre ``(S, 3)`` (x, y, z).

    Only each ball's bounding box is visited, so paper-scale grids stay cheap."""
    axes = [vol_geom.axis_mm(a) for a in ("z", "y", "x")]
    out = np.zeros(vol_geom.shape, dtype=bool)
    for centre in centres_mm:
        box, coords = [], []
        for ax, c in zip(axes, centre[::-1], strict=True):  # z, y, x
            lo, hi = np.searchsorted(ax, c - radius_mm, "left"), np.searchsorted(ax, c + radius_mm, "right")
            box.append(slice(lo, hi))
            coords.append(ax[lo:hi] - c)
        dz, dy, dx = coords
        out[tuple(box)] |= dz[:, None, None] ** 2 + dy[None, :, None] ** 2 + dx[None, None, :] ** 2 <= radius_mm**2
    return out


def segmentation_regions(sample, vol_geom: VolumeGeometry, device: torch.device | str = "cpu") -> SegmentationRegions:
    """Build the masks of ``sample`` on ``vol_geom`` for :func:`segment`.

    Args:
        sample: a ``ctgym.samples.Sample`` (``holder_mask``, ``sample_mask``,
            ``sphere_centres_mm``, ``sphere_radius_mm``).
        vol_geom: the reconstruction grid.
        device: torch device of the masks.
    """
    shape = vol_geom.shape
    holder = np.asarray(sample.holder_mask(vol_geom), dtype=bool)
    region = np.asarray(sample.sample_mask(vol_geom), dtype=bool)
    for name, m in (("holder_mask", holder), ("sample_mask", region)):
        if m.shape != shape:
            raise GeometryError(f"sample.{name} has shape {m.shape}, the grid is {shape}")
    centres = np.asarray(sample.sphere_centres_mm, dtype=np.float64).reshape(-1, 3)  # (S, 3) x, y, z
    spheres = _ball_mask(vol_geom, centres, float(sample.sphere_radius_mm))
    dev = torch.device(device)
    spheres_t = torch.as_tensor(spheres, device=dev)
    holder_t = torch.as_tensor(holder, device=dev)
    body = holder_t & ~_dilate(spheres_t)
    # nearest voxel (k, j, i) of each centre: centre = (k - (n - 1) / 2) * delta along each axis
    zyx = centres[:, ::-1]  # (S, 3) z, y, x
    kji = np.floor(zyx / np.array(vol_geom.voxel_size) + (np.array(shape) - 1) / 2 + 0.5).astype(np.int64)
    idx = kji[np.all((kji >= 0) & (kji < np.array(shape)), axis=1)]  # spheres inside the grid
    sphere_voxels = torch.as_tensor(np.ascontiguousarray(idx).reshape(-1, 3), device=dev)
    blackout = _dilate(holder_t | spheres_t)
    return SegmentationRegions(body, sphere_voxels, torch.as_tensor(region, device=dev), blackout)


def segment(
    volume: torch.Tensor,
    sample,
    vol_geom: VolumeGeometry,
    *,
    min_fraction: float = 5e-6,
    n_thresholds: int = 64,
    regions: SegmentationRegions | None = None,
) -> Segmentation:
    """Threshold the highly absorbing parts of ``volume``, holder blacked out (see module doc).

    Args:
        volume: ``(nz, ny, nx)`` float tensor, the current reconstruction (1/mm), any device.
        sample: the scanned ``ctgym.samples.Sample`` (its holder, spheres and sample region).
        vol_geom: the grid of ``volume``.
        min_fraction: fraction of all voxels that must be segmented to accept a threshold
            (paper: 0.0005 % = 5e-6); at least one voxel.
        n_thresholds: thresholds tried between ``upper`` and ``lower``, both included.
        regions: the masks from :func:`segmentation_regions` (built here if ``None``).

    Returns:
        A :class:`Segmentation`; its ``volume`` has the input's shape, dtype and device.
    """
    if not isinstance(volume, torch.Tensor) or not volume.is_floating_point():
        raise GeometryError(f"volume must be a floating-point torch.Tensor, got {type(volume).__name__}")
    if tuple(volume.shape) != vol_geom.shape:
        raise GeometryError(f"volume has shape {tuple(volume.shape)}, vol_geom {vol_geom.shape}")
    if not 0 <= min_fraction <= 1:
        raise ValueError(f"min_fraction must be in [0, 1], got {min_fraction!r}")
    if int(n_thresholds) != n_thresholds or n_thresholds < 2:
        raise ValueError(f"n_thresholds must be an integer >= 2, got {n_thresholds!r}")
    if regions is None:
        regions = segmentation_regions(sample, vol_geom, volume.device)
    elif tuple(regions.blackout.shape) != vol_geom.shape:
        raise GeometryError(f"regions are for a grid of shape {tuple(regions.blackout.shape)}, not {vol_geom.shape}")
    dev = volume.device
    body, region, blackout = (m.to(dev) for m in (regions.holder_body, regions.sample_region, regions.blackout))
    vol = volume.detach()

    holder_value = float(vol[body].median()) if bool(body.any()) else 0.0
    sv = regions.sphere_voxels.to(dev)
    sphere_value = float(vol[sv[:, 0], sv[:, 1], sv[:, 2]].double().mean()) if sv.shape[0] else math.nan
    sample_max = float(vol[region].max()) if bool(region.any()) else -math.inf
    upper = max(v for v in (sphere_value, sample_max, holder_value) if not math.isnan(v))
    lower = holder_value + (upper - holder_value) / 4.0

    # voxels that may be segmented, sorted; count(> t) for every t at once
    candidates = vol[~blackout]
    candidates = torch.sort(candidates[candidates > lower]).values
    needed = max(1, math.ceil(min_fraction * vol.numel()))
    thresholds = torch.linspace(upper, lower, int(n_thresholds), dtype=torch.float64, device=dev)
    counts = candidates.numel() - torch.searchsorted(candidates.double(), thresholds, right=True)
    hit = torch.nonzero(counts >= needed)
    threshold = float(thresholds[hit[0, 0]]) if hit.numel() else float(lower)

    keep = (vol.double() > threshold) & ~blackout  # float64, as the counts above
    out = torch.where(keep, vol, torch.zeros((), dtype=vol.dtype, device=dev))  # (nz, ny, nx)
    return Segmentation(out, threshold, int(keep.sum()), holder_value, sphere_value, float(upper), float(lower))
