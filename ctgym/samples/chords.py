"""Exact chord lengths of rays through the analytic primitives (calibration templates, and the
holder stem outside the simulation grid).

The calibration fits each sphere's shadow together with the known holder body around it (a POM
disc and stem whose faces and rim cross many shadows' windows). Both are rendered here
analytically -- exact, and far cheaper on a few windows than the voxelised projector:

* :func:`ray_chords` -- chord length of rays through a ``Sphere``, ``Cylinder`` (any axis) or
  ``Box`` (any rotation) of ``ctgym.samples.shapes``; other shapes (voxels, meshes) are not
  supported and are left to the fit's polynomial background.
* :func:`holder_body` -- the holder's body parts grouped by material, calibration spheres left out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["holder_body", "ray_chords", "supports"]

_INF = np.inf


def supports(shape) -> bool:
    """Whether :func:`ray_chords` can render ``shape``."""
    name = type(shape).__name__
    return name in ("Sphere", "Cylinder", "Box")


def _slab(o_a: np.ndarray, e_a: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters ``(t_in, t_out)`` of ``|o_a + t e_a| <= half``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (-half - o_a) / e_a
        t1 = (half - o_a) / e_a
    parallel = np.abs(e_a) < 1e-15
    inside = np.abs(o_a) <= half
    lo = np.where(parallel, np.where(inside, -_INF, _INF), np.minimum(t0, t1))
    hi = np.where(parallel, np.where(inside, _INF, -_INF), np.maximum(t0, t1))
    return lo, hi


def ray_chords(shape, origin, directions) -> np.ndarray:
    """Chord lengths (mm) of rays ``origin + t d`` through ``shape``, for any ``t``.

    Args:
        shape: a ``Sphere``, ``Cylinder`` or ``Box`` (see :func:`supports`).
        origin: ``(3,)`` ray origin (the source), mm.
        directions: ``(..., 3)`` unit ray directions.

    Returns:
        ``(...)`` chord lengths, mm.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    e = np.asarray(directions, dtype=np.float64)
    name = type(shape).__name__
    c = np.asarray(shape.centre_mm, dtype=np.float64)
    w = o - c
    if name == "Sphere":
        t = e @ -w
        d2 = w @ w - t * t
        return 2.0 * np.sqrt(np.clip(shape.radius_mm**2 - d2, 0.0, None))
    if name == "Cylinder":
        a = np.asarray(shape.axis, dtype=np.float64)
        e_a, w_a = e @ a, w @ a
        e_p = e - e_a[..., None] * a  # (..., 3) components across the axis
        w_p = w - w_a * a
        qa = np.einsum("...k,...k->...", e_p, e_p)
        qb = 2.0 * (e_p @ w_p)
        qc = w_p @ w_p - shape.radius_mm**2
        disc = qb * qb - 4.0 * qa * qc
        ok = (qa > 1e-15) & (disc > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        qa_safe = np.where(ok, qa, 1.0)
        lo = np.where(ok, (-qb - sq) / (2.0 * qa_safe), np.where((qa <= 1e-15) & (qc <= 0), -_INF, _INF))
        hi = np.where(ok, (-qb + sq) / (2.0 * qa_safe), np.where((qa <= 1e-15) & (qc <= 0), _INF, -_INF))
        s_lo, s_hi = _slab(np.full(e_a.shape, w_a), e_a, shape.length_mm / 2.0)
        return np.clip(np.minimum(hi, s_hi) - np.maximum(lo, s_lo), 0.0, None)
    if name == "Box":
        r = np.eye(3) if shape.rotation is None else np.asarray(shape.rotation, dtype=np.float64)
        e_l, w_l = e @ r, w @ r  # local coordinates (columns of r are the local axes)
        lo = np.full(e.shape[:-1], -_INF)
        hi = np.full(e.shape[:-1], _INF)
        for i in range(3):
            s_lo, s_hi = _slab(np.full(e_l.shape[:-1], w_l[i]), e_l[..., i], shape.size_mm[i] / 2.0)
            lo, hi = np.maximum(lo, s_lo), np.minimum(hi, s_hi)
        return np.clip(hi - lo, 0.0, None)
    raise TypeError(f"ray_chords supports Sphere, Cylinder and Box shapes, got {name}")


def holder_body(sample) -> tuple[tuple[str, tuple], ...]:
    """The holder's body as ``((material, (shape, ...)), ...)``, one entry per material.

    Takes a ``Sample`` (its ``holder``) or a ``Holder``; the calibration spheres and shapes that
    :func:`ray_chords` cannot render are left out. Anything without holder parts gives ``()``.
    """
    holder = getattr(sample, "holder", sample)
    parts = getattr(holder, "parts", ())
    centres = np.asarray(getattr(holder, "sphere_centres_mm", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    groups: dict[str, list] = {}
    for part in parts:
        shape = part.shape
        if not supports(shape) or part.material == "air":
            continue
        is_sphere = type(shape).__name__ == "Sphere" and len(centres) > 0
        if is_sphere and np.min(np.linalg.norm(centres - np.asarray(shape.centre_mm), axis=1)) < 1e-9:
            continue  # a calibration sphere: it is the template, not the background
        groups.setdefault(part.material, []).append(shape)
    return tuple((m, tuple(s)) for m, s in groups.items())
