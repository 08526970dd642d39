"""Reconstruction quality against the ground truth.

* ``rmse_sample``: RMSE (1/mm) over the sample region (the sample proper dilated by
  ``margin_mm``, holder excluded), where streaks around the absorber land.
* ``rmse_absorber_shell``: RMSE over a shell of ``shell_mm`` around the absorbers, absorbers
  excluded -- the paper's "region around the absorber".
* ``quality``: ``1 - rmse_sample / rms(truth over the region)``; 1 is perfect, 0 is no better
  than an empty volume. Per-step improvements of it sum to the final value (the env's reward).
* ``ssim``: structural similarity (scikit-image) of the sample region's bounding box.
* ``profile_sharpness``: the paper's sharpness figure, mean gradient magnitude along a line profile.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from skimage.metrics import structural_similarity

from ctgym.geometry import VolumeGeometry
from ctgym.samples.sample import LRUCache

__all__ = ["profile_sharpness", "quality_masks", "reconstruction_quality"]


_MASKS = LRUCache(16)  # (sample.key, grid, margin, shell) -> masks


def _masks(sample, vol_geom: VolumeGeometry, margin_mm: float, shell_mm: float):
    voxel = min(vol_geom.voxel_size)
    holder = sample.holder_mask(vol_geom)
    region = ndimage.binary_dilation(sample.sample_mask(vol_geom), iterations=max(1, round(margin_mm / voxel)))
    region &= ~holder
    absorber = sample.absorber_mask(vol_geom)
    shell = ndimage.binary_dilation(absorber, iterations=max(1, round(shell_mm / voxel))) & ~absorber & ~holder
    for m in (region, shell):
        m.setflags(write=False)
    return region, shell


def quality_masks(sample, vol_geom: VolumeGeometry, margin_mm: float = 4.0, shell_mm: float = 6.0):
    """``(region, shell)`` boolean ``(nz, ny, nx)`` masks used by ``reconstruction_quality``."""
    # The content hash, not repr(sample): the repr of every part took 20 ms a call.
    key = (sample.key, vol_geom, float(margin_mm), float(shell_mm))
    masks = _MASKS.get(key)
    if masks is None:
        masks = _masks(sample, vol_geom, float(margin_mm), float(shell_mm))
        _MASKS.put(key, masks)
    return masks


def _rmse(diff: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sqrt(np.mean(diff[mask] ** 2))) if mask.any() else float("nan")


def reconstruction_quality(volume, truth, sample, vol_geom: VolumeGeometry, *, with_ssim: bool = False) -> dict:
    """Quality figures of ``volume`` against ``truth``, both ``(nz, ny, nx)`` in 1/mm."""
    vol = volume.detach().cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)
    gt = truth.detach().cpu().numpy() if isinstance(truth, torch.Tensor) else np.asarray(truth)
    if vol.shape != gt.shape or vol.shape != vol_geom.shape:
        raise ValueError(f"volume {vol.shape}, truth {gt.shape} and grid {vol_geom.shape} must have one shape")
    region, shell = quality_masks(sample, vol_geom)
    diff = vol.astype(np.float64) - gt
    rmse = _rmse(diff, region)
    rms_truth = float(np.sqrt(np.mean(gt[region].astype(np.float64) ** 2))) if region.any() else float("nan")
    out = {
        "rmse_sample": rmse,
        "rmse_absorber_shell": _rmse(diff, shell),
        "quality": 1.0 - rmse / rms_truth if rms_truth > 0 else float("nan"),
    }
    if with_ssim:
        idx = np.argwhere(region)
        lo, hi = idx.min(0), idx.max(0) + 1
        box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        data_range = float(gt.max() - gt.min()) or 1.0
        out["ssim"] = float(structural_similarity(gt[box], vol[box], data_range=data_range))
    return out


def profile_sharpness(volume, start_mm, end_mm, vol_geom: VolumeGeometry, n_samples: int = 256) -> float:
    """Mean |d value / d s| (1/mm per mm) along the straight line profile ``start -> end`` (x, y, z mm)."""
    vol = volume.detach().cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)
    p0, p1 = np.asarray(start_mm, float), np.asarray(end_mm, float)
    t = np.linspace(0.0, 1.0, n_samples)
    pts = p0[None] + t[:, None] * (p1 - p0)[None]  # (n, 3) x, y, z
    nz, ny, nx = vol_geom.shape
    dz, dy, dx = vol_geom.voxel_size
    coords = np.stack([pts[:, 2] / dz + (nz - 1) / 2, pts[:, 1] / dy + (ny - 1) / 2, pts[:, 0] / dx + (nx - 1) / 2])
    values = ndimage.map_coordinates(vol.astype(np.float64), coords, order=1, mode="constant")
    step = np.linalg.norm(p1 - p0) / (n_samples - 1)
    return float(np.mean(np.abs(np.diff(values))) / step)
