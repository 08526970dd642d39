"""Exact chord lengths of rays through the analytic primitives (calibration templates, and the
holder stem outside the simulation grid).

The calibration fits each sphere's shadow together with the known holder body around it (a POM
disc and stem whose faces and rim cross many shadows' windows). Both are rendered here
analytically -- exact, and far cheaper on a few windows than the voxelised projector:

* :func:`ray_chords` -- chord length of rays through a ``Sphere``, ``Cylinder`` (any axis) or
  ``Box`` (any rotation) of ``ctgym.samples.shapes``; other shapes (voxels, meshes) are not
  supported and are left to the fit's polynomial background.
* :func:`detector_chords` -- the same for the rays from a source to a grid of detector points,
  summed over shapes, from a few separable dot products per ray (no ``(..., 3)`` rays are built):
  the calibration's windows.
* :func:`holder_body` -- the holder's body parts grouped by material, calibration spheres left out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["detector_chords", "holder_body", "ray_chords", "supports"]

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


def _vec(x) -> tuple[float, float, float]:
    return tuple(np.asarray(x, dtype=np.float64).reshape(3).tolist())


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _across(x, axis) -> tuple[float, float, float]:
    """The component of ``x`` across the unit ``axis`` (3-tuples of floats)."""
    xa = _dot(x, axis)
    return tuple(xk - xa * ak if ak != 0.0 else xk for xk, ak in zip(x, axis))


class _DetectorRays:
    """The rays ``r = d + rows v + cols u`` from a source through detector points, unnormalised,
    as their three components (each one operation on the whole grid: a term in ``rows`` plus a
    term in ``cols``); dot products with vectors that have zero components skip those (the
    holder's axis is ``z``). What several shapes share (coaxial cylinders: the holder's disc and
    stem) is computed once. Callers hold ``np.errstate(divide="ignore", invalid="ignore")``.

    ``d``, ``u``, ``v``: 3-tuples of floats; ``rows``, ``cols``: float arrays.
    """

    def __init__(self, d, u, v, rows, cols):
        self.shape = np.broadcast(rows, cols).shape
        self.comp = [(d[k] + rows * v[k]) + cols * u[k] for k in range(3)]  # r_x, r_y, r_z
        self._squares = [c * c for c in self.comp]
        self.rr = self._squares[0] + self._squares[1]
        self.rr += self._squares[2]  # |r|^2
        self.norm = np.sqrt(self.rr)  # |r|, mm
        self._memo: dict = {}

    def _once(self, key, make):
        if key not in self._memo:
            self._memo[key] = make()
        return self._memo[key]

    def _combine(self, comp, x) -> np.ndarray:
        """``sum_k x_k comp_k`` over the non-zero ``x_k`` (a new array)."""
        out = None
        for c, xk in zip(comp, x):
            if xk != 0.0:
                out = c * xk if out is None else np.add(out, c * xk, out=out)
        return np.zeros(self.shape) if out is None else out

    def _tube(self, axis):
        """Across ``axis``: the rays' components ``r_p``, ``|r_p|^2``, its inverse, and where a
        ray runs along the axis (``None``: nowhere)."""
        if all(ak == 0.0 or ak == 1.0 for ak in axis):  # a coordinate axis: r_p is r without it
            r_p = [None if ak else c for c, ak in zip(self.comp, axis)]
            squares = [sq for sq, ak in zip(self._squares, axis) if not ak]
            qa = squares[0] + squares[1]
        else:
            r_a = self._combine(self.comp, axis)
            r_p = [c - r_a * ak if ak != 0.0 else c for c, ak in zip(self.comp, axis)]
            qa = r_p[0] * r_p[0]
            qa += r_p[1] * r_p[1]
            qa += r_p[2] * r_p[2]
        inv = 1.0 / qa
        along = qa <= 1e-15 * self.rr if qa.min(initial=np.inf) <= 1e-15 * self.rr.max(initial=0.0) else None
        return r_p, qa, inv, along

    def _slab_terms(self, axis):
        """``1 / (r . axis)`` and where a ray is parallel to the slabs across ``axis`` (as
        :func:`ray_chords`: ``|e . axis| < 1e-15`` for the unit ray; ``None``: nowhere)."""
        r_x = self.comp[axis.index(1.0)] if sorted(axis) == [0.0, 0.0, 1.0] else self._combine(self.comp, axis)
        thr = 1e-15 * self.norm.max(initial=0.0)
        parallel = None
        if not (r_x.min(initial=np.inf) > thr or r_x.max(initial=-np.inf) < -thr):
            parallel = np.abs(r_x) < 1e-15 * self.norm
        return 1.0 / r_x, parallel

    def slab(self, axis, w_x: float, half: float) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameters ``(t_in, t_out)`` (per unit of ``r``) of ``|w_x + t r . axis| <= half``."""
        inv, parallel = self._once(("slab", axis), lambda: self._slab_terms(axis))
        t0 = inv * (-half - w_x)
        t1 = inv * (half - w_x)
        lo = np.minimum(t0, t1)
        hi = np.maximum(t0, t1, out=t1)
        if parallel is not None:
            inside = abs(w_x) <= half
            lo = np.where(parallel, -_INF if inside else _INF, lo)
            hi = np.where(parallel, _INF if inside else -_INF, hi)
        return lo, hi

    def cylinder(self, shape, w) -> np.ndarray:
        """Chord of a cylinder per unit of ``r`` (``w``: source minus its centre). Across the
        axis, ``|w_p + t r_p|^2 = R^2`` is ``qa t^2 - 2 b t + qc = 0`` (``qa = |r_p|^2``,
        ``b = -r_p . w_p``): the roots ``t_mid -+ sqrt(b^2 - qa qc) / qa``, ``t_mid = b / qa``."""
        ax = tuple(shape.axis)
        w_p = _across(w, ax)
        r_p, qa, inv, along = self._once(("tube", ax), lambda: self._tube(ax))

        def offset():
            b = self._combine([c if c is not None else 0.0 for c in r_p], tuple(-x for x in w_p))
            return b * b, b * inv

        b2, t_mid = self._once(("offset", ax, w_p), offset)
        qc = _dot(w_p, w_p) - shape.radius_mm**2
        half = qa * qc
        np.subtract(b2, half, out=half)
        np.maximum(half, 0.0, out=half)  # a miss (negative discriminant): lo == hi, no chord
        np.sqrt(half, out=half)
        half *= inv
        lo = t_mid - half
        hi = np.add(t_mid, half, out=half)
        if along is not None:
            lo = np.where(along, -_INF if qc <= 0 else _INF, lo)
            hi = np.where(along, _INF if qc <= 0 else -_INF, hi)
        s_lo, s_hi = self.slab(ax, _dot(w, ax), shape.length_mm / 2.0)
        np.minimum(hi, s_hi, out=hi)
        np.maximum(lo, s_lo, out=lo)
        hi -= lo
        return np.maximum(hi, 0.0, out=hi)

    def box(self, shape, w) -> np.ndarray:
        """Chord of a box per unit of ``r``: the three slabs of its local axes."""
        r = np.eye(3) if shape.rotation is None else np.asarray(shape.rotation, dtype=np.float64)
        lo = hi = None
        for i in range(3):  # the local axes are the columns of r
            axis = _vec(r[:, i])
            s_lo, s_hi = self.slab(axis, _dot(w, axis), shape.size_mm[i] / 2.0)
            lo = s_lo if lo is None else np.maximum(lo, s_lo, out=lo)
            hi = s_hi if hi is None else np.minimum(hi, s_hi, out=hi)
        hi -= lo
        return np.maximum(hi, 0.0, out=hi)

    def sphere(self, shape, w) -> np.ndarray:
        """Chord of a sphere, mm: ``2 sqrt(R^2 - d^2)`` at the distance ``d`` of its centre."""
        r_w = self._combine(self.comp, w)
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
    few operations per shape run on the whole grid (see ``_DetectorRays``). Lay the grid out
    with its longest axis last (e.g. sub-rays of ``P`` pixels as ``(n, 1, P)`` by ``(1, n, P)``).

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
    d = tuple(a - b for a, b in zip(_vec(detector), s))
    with np.errstate(divide="ignore", invalid="ignore"):
        rays = _DetectorRays(d, _vec(u), _vec(v), np.asarray(rows, dtype=np.float64), np.asarray(cols, dtype=np.float64))
        span = mm = None  # chords per unit of |r| (cylinders, boxes); chords in mm (spheres)
        for shape in shapes:
            name = type(shape).__name__
            if not supports(shape):
                raise TypeError(f"detector_chords supports Sphere, Cylinder and Box shapes, got {name}")
            w = tuple(a - b for a, b in zip(s, _vec(shape.centre_mm)))  # centre to source
            if name == "Sphere":
                part = rays.sphere(shape, w)
                mm = part if mm is None else np.add(mm, part, out=mm)
            else:
                part = rays.cylinder(shape, w) if name == "Cylinder" else rays.box(shape, w)
                span = part if span is None else np.add(span, part, out=span)
    if span is None:
        return np.zeros(rays.shape) if mm is None else mm
    span *= rays.norm
    return span if mm is None else np.add(span, mm, out=span)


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
