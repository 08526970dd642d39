"""Per-material path lengths through a voxelised sample.

The sample is voxelised on the simulation grid (the config's final reconstruction grid refined
by ``physics.supersample``: no inverse crime) and one volume per material is forward-projected:
the fraction of each voxel occupied by that material, estimated from sub-samples no more than
``physics.antialias_mm`` apart (with ``antialias_mm = 0`` the fraction is 0 or 1 from the voxel
centre). Each material volume is cropped to the box it occupies and cut into slabs of bounded
size before projection: the projector is linear and zero outside its grid, so the sum over
crops is the projection of the whole grid. Paths are ``(M, V, rows, cols)`` mm.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
import torch.nn.functional as F

from ctgym.cache import LRUCache
from ctgym.config import Config, PhysicsConfig
from ctgym.ct.projector import Projector
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry
from ctgym.samples.sample import Sample

__all__ = [
    "SLAB_VOXELS",
    "antialias_factor",
    "device_labels",
    "material_fractions",
    "material_paths",
    "simulation_geometry",
]

SLAB_VOXELS = 1 << 27  # voxels of one projected crop (512 MB as float32)

_FRACTION_CACHE_BYTES = 1 << 29


def antialias_factor(vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig) -> int:
    """Sub-samples per axis per voxel so that they are at most ``antialias_mm`` apart (1 if off)."""
    if physics_cfg.antialias_mm <= 0:
        return 1
    return max(1, math.ceil(max(vol_geom.voxel_size) / physics_cfg.antialias_mm - 1e-9))


def simulation_geometry(config: Config) -> VolumeGeometry:
    """The grid measurements are simulated on: the final grid refined by ``supersample``."""
    return config.recon.final_geometry().refined(config.physics.supersample)


_LABELS_ON_DEVICE = LRUCache(2)

_FRACTIONS = LRUCache(4)


def device_labels(sample: Sample, grid: VolumeGeometry, device: torch.device) -> torch.Tensor:
    """``uint8 (nz, ny, nx)`` labels of ``grid`` as a tensor on ``device`` (cached)."""
    key = (sample.key, grid, str(device))
    hit = _LABELS_ON_DEVICE.get(key)
    if hit is None:
        labels = sample.labels(grid)
        if device.type == "cpu":
            with warnings.catch_warnings():  # shared read-only array: never written through
                warnings.simplefilter("ignore", UserWarning)
                hit = torch.from_numpy(labels)
        else:
            hit = torch.from_numpy(np.ascontiguousarray(labels).copy()).to(device)
        _LABELS_ON_DEVICE.put(key, hit)
    return hit


def _index_span(axis: np.ndarray, lo: float, hi: float, half: float) -> tuple[int, int]:
    """Indices ``[a, b)`` of voxels (centres ``axis``, half-width ``half``) touching ``[lo, hi]``."""
    return int(np.searchsorted(axis, lo - half, side="left")), int(np.searchsorted(axis, hi + half, side="right"))


def _crops(sample: Sample, vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig, device: torch.device):
    """The non-air materials' fraction slabs.

    Returns ``(names, [(fractions, slab grid, centre offset xyz mm, (k, j, i) start)])``.

    One crop holds all materials: the union of the bounding boxes of every non-air part (a
    conservative box: voxels of other materials inside it simply get fraction 0), cut into
    z-slabs of at most ``SLAB_VOXELS`` voxels per material, each slab a ``(M, nz', ny', nx')``
    stack of the fractions in the order of ``names`` (materials with no voxel are left out).
    """
    f = antialias_factor(vol_geom, physics_cfg)
    labels = device_labels(sample, vol_geom.refined(f), device)
    axes = [vol_geom.axis_mm(a) for a in ("x", "y", "z")]
    halves = [vol_geom.voxel_size[2], vol_geom.voxel_size[1], vol_geom.voxel_size[0]]
    ids = [m for m, name in enumerate(sample.materials) if m != 0]
    boxes = [p.shape.bounds() for p in sample.all_parts if p.material != "air" and p.material in sample.materials]
    if not ids or not boxes:
        return (), []
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    (x0, x1), (y0, y1), (z0, z1) = (_index_span(axes[a], lo[a], hi[a], halves[a] / 2) for a in range(3))
    if x0 >= x1 or y0 >= y1 or z0 >= z1:
        return (), []
    ny, nx = y1 - y0, x1 - x0
    step = max(1, SLAB_VOXELS // (ny * nx * len(ids)))
    slabs, present = [], torch.zeros(len(ids), dtype=torch.bool)
    for k in range(z0, z1, step):
        kk = min(k + step, z1)
        frac = torch.empty((len(ids), kk - k, ny, nx), dtype=torch.float32, device=device)  # (M, nz', ny', nx')
        block = labels[k * f : kk * f, y0 * f : y1 * f, x0 * f : x1 * f]
        for c, m in enumerate(ids):
            one = (block == m).to(torch.float32)
            frac[c] = F.avg_pool3d(one[None, None], kernel_size=f)[0, 0] if f > 1 else one
        here = frac.reshape(len(ids), -1).any(dim=1).cpu()
        if not bool(here.any()):
            continue
        present |= here
        slab = VolumeGeometry((kk - k, ny, nx), vol_geom.voxel_size)
        offset = (
            np.array(
                [
                    axes[0][x0] + axes[0][x1 - 1],
                    axes[1][y0] + axes[1][y1 - 1],
                    axes[2][k] + axes[2][kk - 1],
                ]
            )
            / 2
        )
        slabs.append((frac, slab, offset, (k, y0, x0)))
    keep = torch.nonzero(present).view(-1).tolist()
    if not keep:
        return (), []
    if len(keep) < len(ids):
        slabs = [(frac[keep].contiguous(), slab, offset, start) for frac, slab, offset, start in slabs]
    return tuple(sample.materials[ids[c]] for c in keep), slabs


def material_fractions(
    sample: Sample, vol_geom: VolumeGeometry, physics_cfg: PhysicsConfig, device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """Per non-air material, the ``(nz, ny, nx)`` float32 fraction of each voxel it occupies."""
    dev = torch.device(device)
    names, slabs = _crops(sample, vol_geom, physics_cfg, dev)
    vol = torch.zeros((len(names), *vol_geom.shape), dtype=torch.float32, device=dev)  # (M, nz, ny, nx)
    for frac, _, _, (k, j, i) in slabs:
        vol[:, k : k + frac.shape[1], j : j + frac.shape[2], i : i + frac.shape[3]] = frac
    return {name: vol[c] for c, name in enumerate(names)}


def _shifted(geom: ConeBeamGeometry, offset_xyz: np.ndarray) -> ConeBeamGeometry:
    """The geometry seen from a grid centred at ``offset_xyz`` instead of the origin."""
    return ConeBeamGeometry(geom.src - offset_xyz, geom.det - offset_xyz, geom.u, geom.v, geom.det_shape)


def material_paths(
    sample: Sample,
    vol_geom: VolumeGeometry,
    geom: ConeBeamGeometry,
    physics_cfg: PhysicsConfig,
    device: torch.device | str = "cpu",
) -> tuple[tuple[str, ...], torch.Tensor]:
    """Path lengths of every non-air material of ``sample`` on the grid ``vol_geom``.

    Returns:
        ``(materials, paths)``: ``M`` names and a ``(M, V, rows, cols)`` float32 tensor in mm.
    """
    dev = torch.device(device)
    key = (sample.key, vol_geom, physics_cfg.antialias_mm, str(dev))
    crops = _FRACTIONS.get(key)
    if crops is None:
        crops = _crops(sample, vol_geom, physics_cfg, dev)
        nbytes = sum(c[0].numel() * 4 for c in crops[1])
        if nbytes <= _FRACTION_CACHE_BYTES:
            _FRACTIONS.put(key, crops)
    names, slabs = crops
    paths = torch.zeros(
        (len(names), geom.n_views, *geom.det_shape), dtype=torch.float32, device=dev
    )  # (M, V, rows, cols)
    for frac, slab, offset, _ in slabs:  # every material of a slab in one pass: one plan, shared grids
        paths += Projector(slab, _shifted(geom, offset), dev, share_plans=False).forward(frac)  # views planned once
    return tuple(names), paths
