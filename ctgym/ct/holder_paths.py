"""The holder's parts rendered exactly: chords instead of voxels.

The calibration measures the sphere shadows to a hundredth of a pixel, finer than a voxelised
sphere's shadow is right. So the simulator leaves the holder's calibration spheres out of the
voxelised volumes -- the voxels keep the material around them, the holder's POM -- and adds
each sphere's exact chord ``2 sqrt(R^2 - d^2)`` (``d`` the ray's distance from its centre,
``Shape.chords``) to its material and subtracts it from the host material it displaces. The
holder's body parts that nothing else overlaps (the POM disc and the whole stem, also below the
grid) are rendered the same way (:func:`analytic_holder`, :func:`analytic_paths`,
:func:`outside_grid_paths`).

A detector pixel integrates over its area; the model averages the *path lengths* of
:data:`SPHERE_SUBPIXELS` x :data:`SPHERE_SUBPIXELS` sub-rays on a regular grid over each pixel
(not the intensities ``exp(-mu L)``): exact for the line integral of a monochromatic beam, an
approximation of the detected intensity where the path changes within a pixel (a rim),
overstating ``-log`` there by about ``var(mu L) / 2`` over the pixel. Pixels where the path is
linear across the pixel (its centre value equals the mean of its corners' to
``_LINEAR_TOL_MM``) take the centre value, which is then the same mean; only the pixels of a
part's projected bounding box are evaluated. Ground truths and reconstruction grids keep the
voxelised holder. A sphere is rendered so only where it is whole (no later sample part
overrides it) in one host material, a body part only where no other part's bounding box shares
volume with its own; others stay voxelised.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ctgym.cache import LRUCache
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry
from ctgym.samples.sample import Sample
from ctgym.samples.shapes import Box, Cylinder, Sphere

__all__ = ["SPHERE_SUBPIXELS", "add_paths", "analytic_holder", "analytic_paths", "outside_grid_paths"]

SPHERE_SUBPIXELS = 4
"""Sub-rays per pixel side over which the exact holder parts' path lengths are averaged."""


def outside_grid_paths(sample: Sample, grid: VolumeGeometry, geom: ConeBeamGeometry) -> dict[str, np.ndarray]:
    """Exact path lengths ``(V, rows, cols)`` through the parts of unbounded holder parts (the
    stem) that lie below the simulation grid, per material.

    The stem runs from the holder down to the gripper, out of the simulated cube; its part
    outside the grid is rendered analytically (``Shape.chords``), so the detector sees
    the whole rod, as the calibration's shadow model assumes.
    """
    z_low = -grid.extent_mm[0] / 2.0
    out: dict[str, np.ndarray] = {}
    for part in sample.holder.parts:
        shape = part.shape
        if part.bounded or not isinstance(shape, Cylinder) or abs(abs(shape.axis[2]) - 1.0) > 1e-12:
            continue
        lo = shape.centre_mm[2] - shape.length_mm / 2.0
        hi = min(shape.centre_mm[2] + shape.length_mm / 2.0, z_low)
        if hi <= lo:
            continue
        below = Cylinder((shape.centre_mm[0], shape.centre_mm[1], (lo + hi) / 2.0), shape.radius_mm, hi - lo)
        rows, cols = geom.det_shape
        c = np.arange(cols) - (cols - 1) / 2.0
        r = np.arange(rows) - (rows - 1) / 2.0
        acc = np.zeros((geom.n_views, rows, cols))
        for k in range(geom.n_views):
            pix = geom.det[k] + c[None, :, None] * geom.u[k] + r[:, None, None] * geom.v[k]  # (rows, cols, 3)
            d = pix - geom.src[k]
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            acc[k] = below.chords(geom.src[k], d)
        out[part.material] = out.get(part.material, 0.0) + acc
    return out


def add_paths(names, paths, extra: dict[str, np.ndarray]):
    """``paths`` ``(M, V, rows, cols)`` with ``extra`` per material added (new materials appended)."""
    names = list(names)
    for material, lengths in extra.items():
        t = torch.as_tensor(lengths, dtype=paths.dtype, device=paths.device)
        if material in names:
            paths[names.index(material)] += t
        else:
            names.append(material)
            paths = torch.cat([paths, t[None]])
    return tuple(names), paths


_ANALYTIC = LRUCache(8)


def _boxes_overlap(a, b, tol: float = 1e-6) -> bool:
    """Whether two ``(lo (3,), hi (3,))`` bounding boxes share a volume (touching faces do not)."""
    return bool(np.all(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]) > tol))


def analytic_holder(sample: Sample) -> tuple[Sample, tuple[tuple[object, str, str | None], ...]]:
    """The holder parts ``simulate`` renders exactly, and the sample left to voxelise.

    Returns ``(rest, parts)``: ``rest`` is ``sample`` without those parts (its holder keeps its
    sphere centres, only the parts go), ``parts`` is ``((shape, material, host), ...)`` for
    :func:`analytic_paths`:

    * a calibration sphere, if it is whole in ``sample`` (its centre and 14 points just inside its
      surface have its material) and the sample without the spheres has one material there, the
      ``host`` it displaces;
    * a body part with exact chords (``Cylinder``, ``Box``; the stem in full, also below
      the simulation grid) whose bounding box shares no volume with any other part's but the
      spheres': nothing overrides it and it displaces nothing (``host`` ``None``).

    Others stay voxelised (then a sphere's host is still the voxelised material around it).
    Cached per sample.
    """
    hit = _ANALYTIC.get(sample.key)
    if hit is not None:
        return hit
    holder = sample.holder
    centres = holder.sphere_centres_mm

    def is_cal(part) -> bool:
        return (
            isinstance(part.shape, Sphere)
            and len(centres) > 0
            and float(np.min(np.linalg.norm(centres - np.asarray(part.shape.centre_mm), axis=1))) < 1e-9
        )

    def without(parts_out) -> Sample:
        h = replace(holder, parts=tuple(p for p in holder.parts if p not in parts_out))
        return Sample(sample.name, sample.parts, absorber_materials=sample.absorber_materials, holder=h)

    cal = [p for p in holder.parts if is_cal(p)]
    no_spheres = without(cal) if cal else sample
    dirs = np.concatenate(
        [np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / np.sqrt(3)]
    )
    chosen: list = []
    for part in cal:
        shape = part.shape
        pts = np.asarray(shape.centre_mm) + np.concatenate([np.zeros((1, 3)), 0.98 * shape.radius_mm * dirs])
        whole = np.all(sample.labels_at(pts) == sample.label_of(part.material))
        host = no_spheres.labels_at(pts)
        if whole and np.all(host == host[0]):
            chosen.append((part, no_spheres.materials[int(host[0])]))
    others = [p for p in sample.all_parts if not is_cal(p)]
    for part in holder.parts:
        if is_cal(part) or part.material == "air" or not isinstance(part.shape, (Cylinder, Box)):
            continue
        box = part.shape.bounds()
        if not any(q is not part and _boxes_overlap(box, q.shape.bounds()) for q in others):
            chosen.append((part, None))
    out = (
        without([p for p, _ in chosen]) if chosen else sample,
        tuple((p.shape, p.material, host) for p, host in chosen),
    )
    _ANALYTIC.put(sample.key, out)
    return out


_LINEAR_TOL_MM = 1e-4
"""A pixel whose central path differs from the mean of its corners' by less than this (mm) is
taken as linear across the pixel (its mean path is the central one); others are sub-sampled."""


def analytic_paths(parts, geom: ConeBeamGeometry, subpixels: int = SPHERE_SUBPIXELS) -> dict[str, np.ndarray]:
    """Path lengths ``(V, rows, cols)`` mm, per material, of exactly rendered parts.

    Args:
        parts: ``((shape, material, host), ...)`` (:func:`analytic_holder`): each shape's chord
            (``Shape.chords``) is added to ``material`` and subtracted from
            ``host`` (the material it displaces; nothing for ``None`` or ``"air"``).
        geom: the views.
        subpixels: a pixel's path is the mean over ``subpixels x subpixels`` sub-rays at the
            centres of a regular grid over its area (see the module docstring). Pixels where
            the path is linear (its centre value is the mean of its four corners' to
            ``_LINEAR_TOL_MM``) take the central value: the same mean, for a fraction of the rays.
    """
    rows, cols = geom.det_shape
    n = int(subpixels)
    sub = (np.arange(n) + 0.5) / n - 0.5  # (n,) sub-ray offsets, pixels
    out: dict[str, np.ndarray] = {}
    for k in range(geom.n_views):
        s, d0, u, v = geom.src[k], geom.det[k], geom.u[k], geom.v[k]
        for shape, material, host in parts:
            box = _pixel_box(shape, s, d0, u, v, (rows, cols))
            if box is None:
                continue
            (r0, r1), (c0, c1) = box
            rc = np.arange(r0, r1) - (rows - 1) / 2.0
            cc = np.arange(c0, c1) - (cols - 1) / 2.0
            centre = _unit_rays(s, d0, u, v, *np.meshgrid(rc, cc, indexing="ij"))  # (h, w, 3)
            corner = _unit_rays(
                s, d0, u, v, *np.meshgrid(np.r_[rc - 0.5, rc[-1] + 0.5], np.r_[cc - 0.5, cc[-1] + 0.5], indexing="ij")
            )
            lc = shape.chords(s, centre)  # (h, w)
            lk = shape.chords(s, corner)  # (h + 1, w + 1)
            mean4 = 0.25 * (lk[:-1, :-1] + lk[1:, :-1] + lk[:-1, 1:] + lk[1:, 1:])
            ii, jj = np.nonzero(np.abs(lc - mean4) > _LINEAR_TOL_MM)
            path = lc
            if ii.size:
                e = _unit_rays(
                    s, d0, u, v, rc[ii][:, None, None] + sub[None, :, None], cc[jj][:, None, None] + sub[None, None, :]
                )  # (P, n, n, 3)
                path[ii, jj] = shape.chords(s, e).mean(axis=(1, 2))
            for name, sign in ((material, 1.0), (host, -1.0)):
                if name is None or name == "air":
                    continue
                out.setdefault(name, np.zeros((geom.n_views, rows, cols)))[k, r0:r1, c0:c1] += sign * path
    return out


def _unit_rays(src, det, u, v, r_off, c_off) -> np.ndarray:
    """Unit rays ``(..., 3)`` from ``src`` through detector points ``det + c_off u + r_off v``."""
    e = det + c_off[..., None] * u + r_off[..., None] * v - src
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def _pixel_box(shape, src, det, u, v, det_shape) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """Pixel ranges ``((r0, r1), (c0, c1))`` holding the shadow of ``shape``'s bounding box (a
    pixel of margin), clipped to the detector; ``None`` if it misses, the whole detector if the
    box reaches behind the source's plane."""
    rows, cols = det_shape
    lo, hi = shape.bounds()
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(3, -1).T  # (8, 3)
    normal = np.cross(u, v)
    depth = (corners - src) @ normal
    if not np.all(depth * ((det - src) @ normal) > 0):
        return (0, rows), (0, cols)
    t = ((det - src) @ normal) / depth  # (8,) where the ray through each corner meets the detector
    hit = src + t[:, None] * (corners - src) - det
    pc = hit @ u / (u @ u) + (cols - 1) / 2.0
    pr = hit @ v / (v @ v) + (rows - 1) / 2.0
    r0, r1 = max(int(np.floor(pr.min())) - 1, 0), min(int(np.ceil(pr.max())) + 2, rows)
    c0, c1 = max(int(np.floor(pc.min())) - 1, 0), min(int(np.ceil(pc.max())) + 2, cols)
    if r0 >= r1 or c0 >= c1:
        return None
    return (r0, r1), (c0, c1)
