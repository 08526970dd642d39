"""Exact chord lengths of rays through the analytic primitives (calibration templates, and the
holder stem outside the simulation grid).

The calibration fits each sphere's shadow together with the known holder body around it (a POM
disc and stem whose faces and rim cross many shadows' windows). Both are rendered here
analytically -- exact, and far cheaper on a few windows than the voxelised projector:

* :func:`ray_chords` -- chord length of rays through a ``Sphere``, ``Cylinder`` (any axis) or
  ``Box`` (any rotation) of ``ctgym.samples.shapes`` (each shape's own ``chords`` method); other
  shapes (voxels, meshes) have none and are left to the fit's polynomial background.
* :func:`detector_chords` -- the same for the rays from a source to a grid of detector points,
  summed over shapes, from a few separable dot products per ray (no ``(..., 3)`` rays are built):
  the calibration's windows.
* :func:`holder_body` -- the holder's body parts grouped by material, calibration spheres left out.
"""

from __future__ import annotations

import numpy as np

from ctgym.samples.shapes import Cylinder, Sphere

__all__ = ["detector_chords", "holder_body", "ray_chords", "supports"]

_INF = np.inf


def supports(shape) -> bool:
    """Whether ``shape`` has exact chords (:meth:`ctgym.samples.shapes.Shape.chords`)."""
    return bool(getattr(shape, "has_exact_chords", False))


def ray_chords(shape, origin, directions) -> np.ndarray:
    """Chord lengths (mm) of rays ``origin + t d`` through ``shape``: ``shape.chords``.

    Args:
        shape: a ``Sphere``, ``Cylinder`` or ``Box`` (see :func:`supports`).
        origin: ``(3,)`` ray origin (the source), mm.
        directions: ``(..., 3)`` unit ray directions.

    Returns:
        ``(...)`` chord lengths, mm.

    Raises:
        TypeError: ``shape`` has no exact chords.
    """
    if not supports(shape):
        raise TypeError(f"ray_chords supports Sphere, Cylinder and Box shapes, got {type(shape).__name__}")
    return shape.chords(origin, directions)


def _vec(x) -> tuple[float, float, float]:
    return tuple(np.asarray(x, dtype=np.float64).reshape(3).tolist())


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub(a, b) -> tuple[float, float, float]:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def _across(x, axis) -> tuple[float, float, float]:
    """The component of ``x`` across the unit ``axis`` (3-tuples of floats)."""
    xa = _dot(x, axis)
    return tuple(xk - xa * ak if ak != 0.0 else xk for xk, ak in zip(x, axis, strict=True))


class _DetectorRays:
    """The rays ``r = d + rows v + cols u`` from a source through detector points, unnormalised,
    as their three components (each one operation on the whole grid: a term in ``rows`` plus a
    term in ``cols``); dot products with vectors that have zero components skip those (the
    holder's axis is ``z``). Callers hold ``np.errstate(divide="ignore", invalid="ignore")``.

    ``d``, ``u``, ``v``: 3-tuples of floats; ``rows``, ``cols``: float arrays.
    """

    def __init__(self, d, u, v, rows, cols):
        self.shape = np.broadcast(rows, cols).shape
        self.comp = [(d[k] + rows * v[k]) + cols * u[k] for k in range(3)]  # r_x, r_y, r_z
        self.squares = [c * c for c in self.comp]
        self.rr = self.squares[0] + self.squares[1]
        self.rr += self.squares[2]  # |r|^2
        self.norm = np.sqrt(self.rr)  # |r|, mm
        self.rr_max = float(self.rr.max(initial=0.0))

    def dot(self, x) -> np.ndarray:
        """``r . x`` for a 3-tuple ``x``: a new array, or one of the components (not to be
        written into) where ``x`` is a coordinate axis."""
        if sorted(x) == [0.0, 0.0, 1.0]:
            return self.comp[x.index(1.0)]
        out = None
        for c, xk in zip(self.comp, x, strict=True):
            if xk != 0.0:
                out = c * xk if out is None else np.add(out, c * xk, out=out)
        return np.zeros(self.shape) if out is None else out

    def slab(self, axis, w_x: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameters ``(t_in, t_out)`` ``(C, ...)`` (per unit of ``r``) of ``C`` slabs
        ``|w_x + t r . axis| <= half`` across one ``axis`` (``w_x``, ``half``: ``(C, 1, ...)``)."""
        r_x = self.dot(axis)
        inv = 1.0 / r_x
        t0 = inv * (-half - w_x)  # (C, ...)
        t1 = inv * (half - w_x)
        lo = np.minimum(t0, t1)
        hi = np.maximum(t0, t1, out=t1)
        # A ray parallel to the slabs (as ray_chords: |e . axis| < 1e-15 for the unit ray): inside or not.
        thr = 1e-15 * self.rr_max**0.5
        if not (r_x.min(initial=np.inf) > thr or r_x.max(initial=-np.inf) < -thr):
            parallel = np.abs(r_x) < 1e-15 * self.norm
            inside = np.abs(w_x) <= half
            lo = np.where(parallel, np.where(inside, -_INF, _INF), lo)
            hi = np.where(parallel, np.where(inside, _INF, -_INF), hi)
        return lo, hi

    def tubes(self, axis, ws, shapes) -> np.ndarray:
        """Summed chords per unit of ``r`` of coaxial cylinders ``shapes`` (one axis, one line
        of centres; ``ws`` the source minus each one's centre, 3-tuples). Across the axis,
        ``|w_p + t r_p|^2 = R^2`` is ``qa t^2 - 2 b t + qc = 0`` (``qa = |r_p|^2``,
        ``b = -r_p . w_p``): the roots ``t_mid -+ sqrt(b^2 - qa qc) / qa``, ``t_mid = b / qa``."""
        if sorted(axis) == [0.0, 0.0, 1.0]:  # a coordinate axis: r_p is r without it
            r_p = [c for c, ak in zip(self.comp, axis, strict=True) if not ak]
            squares = [sq for sq, ak in zip(self.squares, axis, strict=True) if not ak]
            w_p = [wk for wk, ak in zip(ws[0], axis, strict=True) if not ak]
            qa = squares[0] + squares[1]
        else:
            r_a = self.dot(axis)
            r_p = [c - r_a * ak if ak != 0.0 else c for c, ak in zip(self.comp, axis, strict=True)]
            w_p = list(_across(ws[0], axis))
            qa = r_p[0] * r_p[0]
            qa += r_p[1] * r_p[1]
            qa += r_p[2] * r_p[2]
        inv = 1.0 / qa
        b = None  # -(r_p . w_p)
        for c, wk in zip(r_p, w_p, strict=True):
            if wk != 0.0:
                b = c * -wk if b is None else np.add(b, c * -wk, out=b)
        b = np.zeros(self.shape) if b is None else b
        t_mid = b * inv
        b *= b
        # Per cylinder, (C, 1, ...) against the grid's (...)
        col = (-1,) + (1,) * len(self.shape)
        qc = np.array([sum(wk * wk for wk in w_p) - sh.radius_mm**2 for sh in shapes]).reshape(col)
        w_a = np.array([_dot(w, axis) for w in ws]).reshape(col)
        half_len = np.array([sh.length_mm / 2.0 for sh in shapes]).reshape(col)
        half = qa * qc  # (C, ...)
        np.subtract(b, half, out=half)
        np.maximum(half, 0.0, out=half)  # a miss (negative discriminant): lo == hi, no chord
        np.sqrt(half, out=half)
        half *= inv
        lo = t_mid - half
        hi = np.add(t_mid, half, out=half)
        if qa.min(initial=np.inf) <= 1e-15 * self.rr_max:  # rays along the axis: inside the tube or not
            along = qa <= 1e-15 * self.rr
            lo = np.where(along, np.where(qc <= 0, -_INF, _INF), lo)
            hi = np.where(along, np.where(qc <= 0, _INF, -_INF), hi)
        s_lo, s_hi = self.slab(axis, w_a, half_len)
        np.minimum(hi, s_hi, out=hi)
        np.maximum(lo, s_lo, out=lo)
        hi -= lo
        np.maximum(hi, 0.0, out=hi)
        return hi[0] if len(hi) == 1 else hi.sum(axis=0)

    def box(self, shape, w) -> np.ndarray:
        """Chord of a box per unit of ``r``: the three slabs of its local axes."""
        r = np.eye(3) if shape.rotation is None else np.asarray(shape.rotation, dtype=np.float64)
        lo = hi = None
        col = np.ones(1 + len(self.shape), dtype=int)
        for i in range(3):  # the local axes are the columns of r
            axis = _vec(r[:, i])
            s_lo, s_hi = self.slab(axis, np.full(col, _dot(w, axis)), np.full(col, shape.size_mm[i] / 2.0))
            lo = s_lo if lo is None else np.maximum(lo, s_lo, out=lo)
            hi = s_hi if hi is None else np.minimum(hi, s_hi, out=hi)
        hi -= lo
        return np.maximum(hi, 0.0, out=hi)[0]

    def sphere(self, shape, w) -> np.ndarray:
        """Chord of a sphere, mm: ``2 sqrt(R^2 - d^2)`` at the distance ``d`` of its centre."""
        r_w = self.dot(w)
        d2 = r_w * r_w
        d2 /= self.rr
        np.subtract(_dot(w, w), d2, out=d2)
        chord = np.subtract(shape.radius_mm**2, d2, out=d2)
        np.maximum(chord, 0.0, out=chord)
        np.sqrt(chord, out=chord)
        chord *= 2.0
        return chord


def detector_chords(shapes, source, detector, u, v, rows, cols) -> np.ndarray:
    """Summed chord lengths (mm) through ``shapes`` of the rays from ``source`` through the
    detector points ``detector + cols u + rows v``.

    The same chords as :func:`ray_chords` (to rounding), without building a ``(..., 3)`` ray:
    each component of a ray is a term in ``rows`` plus a term in ``cols``, so on a grid only a
    few operations per shape run on the whole grid (see ``_DetectorRays``), and cylinders on one
    axis (the holder's disc and stem) share them. Lay the grid out with its longest axis last
    (e.g. sub-rays of ``P`` pixels as ``(n, 1, P)`` by ``(1, n, P)``).

    Args:
        shapes: a sequence of ``Sphere``, ``Cylinder`` or ``Box`` (see :func:`supports`).
        source: ``(3,)`` the rays' origin, mm.
        detector: ``(3,)`` the detector point at ``rows = cols = 0``, mm.
        u, v: ``(3,)`` the steps per unit of ``cols`` and of ``rows``, mm.
        rows, cols: detector coordinates, arrays broadcastable against each other.

    Returns:
        chord lengths, mm, of the shape ``rows`` and ``cols`` broadcast to (a new array).
    """
    s = _vec(source)
    d = _sub(_vec(detector), s)
    spheres, boxes, tubes = [], [], {}
    for shape in shapes:
        if not supports(shape):
            raise TypeError(f"detector_chords supports Sphere, Cylinder and Box shapes, got {type(shape).__name__}")
        w = _sub(s, _vec(shape.centre_mm))  # centre to source
        if isinstance(shape, Cylinder):
            axis = tuple(shape.axis)
            tubes.setdefault((axis, _across(w, axis)), []).append((shape, w))  # coaxial: one line of centres
        else:
            (spheres if isinstance(shape, Sphere) else boxes).append((shape, w))
    with np.errstate(divide="ignore", invalid="ignore"):
        rays = _DetectorRays(
            d, _vec(u), _vec(v), np.asarray(rows, dtype=np.float64), np.asarray(cols, dtype=np.float64)
        )
        span = None  # chords per unit of |r| (cylinders, boxes)
        for (axis, _), group in tubes.items():
            part = rays.tubes(axis, [w for _, w in group], [shape for shape, _ in group])
            span = part if span is None else np.add(span, part, out=span)
        for shape, w in boxes:
            part = rays.box(shape, w)
            span = part if span is None else np.add(span, part, out=span)
        if span is not None:
            span *= rays.norm
        for shape, w in spheres:  # chords in mm
            part = rays.sphere(shape, w)
            span = part if span is None else np.add(span, part, out=span)
    return np.zeros(rays.shape) if span is None else span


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
        is_sphere = isinstance(shape, Sphere) and len(centres) > 0
        if is_sphere and np.min(np.linalg.norm(centres - np.asarray(shape.centre_mm), axis=1)) < 1e-9:
            continue  # a calibration sphere: it is the template, not the background
        groups.setdefault(part.material, []).append(shape)
    return tuple((m, tuple(s)) for m, s in groups.items())
