"""The ground-truth attenuation volume the reconstructions are measured against."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ctgym.cache import LRUCache
from ctgym.config import PhysicsConfig
from ctgym.ct.paths import SLAB_VOXELS, antialias_factor, device_labels
from ctgym.ct.spectrum import effective_mu
from ctgym.geometry import VolumeGeometry
from ctgym.samples.sample import Sample

__all__ = ["ground_truth_volume"]

_TRUTH_CACHE_VOXELS = 1 << 21  # ground truths up to 8 MB are kept
_TRUTH = LRUCache(256, max_bytes=64 << 20, sizeof=lambda t: t.numel() * t.element_size())
"""(sample, grid, physics, device) -> volume: the loop truths (128 kB at ``fast``) of every sample
of a 256-sample training pool, or eight of the largest kept."""


def ground_truth_volume(
    sample: Sample,
    vol_geom: VolumeGeometry,
    physics_cfg: PhysicsConfig,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """``(nz, ny, nx)`` float32 attenuation (1/mm) at the effective energy, for quality metrics.

    Each voxel is the mean of ``effective_mu`` over sub-samples of a finer grid (refined by
    at least 2, and so that sub-samples are at most ``antialias_mm`` apart), so partial
    volumes at edges are right. Holder included. Volumes of loop size are kept per sample and
    grid (every episode on a training sample needs the same one); a fresh copy is returned.
    """
    dev = torch.device(device)
    key = (sample.key, vol_geom, physics_cfg, str(dev))
    hit = _TRUTH.get(key)
    if hit is not None:
        return hit.clone()
    f = max(2, antialias_factor(vol_geom, physics_cfg))
    fine = vol_geom.refined(f)
    lut = torch.tensor(
        [0.0 if m == "air" else effective_mu(m, physics_cfg) for m in sample.materials], dtype=torch.float32, device=dev
    )
    labels = device_labels(sample, fine, dev)
    out = torch.empty(vol_geom.shape, dtype=torch.float32, device=dev)  # (nz, ny, nx)
    step = max(1, SLAB_VOXELS // (fine.shape[1] * fine.shape[2] * f))
    for k in range(0, vol_geom.shape[0], step):
        kk = min(k + step, vol_geom.shape[0])
        mu = lut[labels[k * f : kk * f].long()]
        out[k:kk] = F.avg_pool3d(mu[None, None], kernel_size=f)[0, 0]
    if vol_geom.n_voxels <= _TRUTH_CACHE_VOXELS:
        _TRUTH.put(key, out.clone())
    return out
