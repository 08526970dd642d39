"""Analytic solid primitives a sample is built from, voxelised by testing voxel centres.

Every shape lives in the sample frame (mm, ``(x, y, z)``) and answers four questions:

* ``contains(points)``: which of ``(N, 3)`` points lie inside (boundary included);
* ``mask(xs, ys, zs)``: the same on the axis-aligned grid spanned by three coordinate
  vectors, as a ``bool (nz, ny, nx)`` array (a fast path for rasterising);
* ``bounds()``: the axis-aligned bounding box ``(lo, hi)``, each ``(3,)`` ``(x, y, z)`` mm;
* ``volume_mm3`` and ``max_radius_mm`` (distance of the farthest point from the origin);
* ``chords(origin, directions)``: the exact chord lengths of rays through the solid, for the
  analytic ``Box``, ``Cylinder`` and ``Sphere`` (``has_exact_chords``); the array-backed shapes
  have none.

Shapes are frozen value types; ``key()`` is a string that identifies the shape exactly (the
``repr`` of the analytic shapes, a content digest for the array-backed ones) and is used for
cache keys. ``translated(offset)`` returns the same shape moved by ``offset`` mm.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ctgym.errors import SampleError

__all__ = [
    "Box",
    "Cylinder",
    "MeshShape",
    "Shape",
    "Sphere",
    "VoxelShape",
    "label_extent",
    "random_rotation",
]

_SLAB_VOXELS = 1 << 22  # voxels a slab of a labelled grid holds while it is scanned


def label_extent(labels: np.ndarray, value: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Index bounds ``(lo, hi)`` (``(z, y, x)``, inclusive) and count of the voxels equal to
    ``value`` (``None``: not 0) in an integer ``(z, y, x)`` grid, scanned in ``z`` slabs so the
    memory used is a few MB whatever the grid's size. ``count == 0``: ``lo``, ``hi`` are empty."""
    nz, ny, nx = labels.shape
    step = max(1, _SLAB_VOXELS // max(1, ny * nx))
    any_z = np.zeros(nz, bool)
    any_y = np.zeros(ny, bool)
    any_x = np.zeros(nx, bool)
    count = 0
    for k in range(0, nz, step):
        slab = labels[k : k + step]
        hit = slab != 0 if value is None else slab == value  # (nz', ny, nx)
        count += int(np.count_nonzero(hit))
        any_z[k : k + step] = hit.any(axis=(1, 2))
        any_y |= hit.any(axis=(0, 2))
        any_x |= hit.any(axis=(0, 1))
    if not count:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    axes = (np.flatnonzero(any_z), np.flatnonzero(any_y), np.flatnonzero(any_x))
    return np.array([a[0] for a in axes]), np.array([a[-1] for a in axes]), count


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size != 3 or not np.all(np.isfinite(arr)):
        raise SampleError(f"{name} must be a finite (x, y, z) triple in mm, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise SampleError(f"{name} must be a positive finite length in mm, got {value!r}")
    return v


def _rotation(value, name: str = "rotation"):
    """A proper rotation as a tuple of row tuples, or ``None`` for the identity."""
    if value is None:
        return None
    r = np.asarray(value, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise SampleError(f"{name} must be a (3, 3) rotation matrix, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
        raise SampleError(f"{name} must be orthonormal with determinant +1, got {r.tolist()!r}")
    if np.array_equal(r, np.eye(3)):
        return None
    return tuple(tuple(float(x) for x in row) for row in r)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly (Haar measure) from ``rng``: a normalised Gaussian quaternion."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _grid(xs, ys, zs):
    """Broadcastable ``(1, 1, nx)``, ``(1, ny, 1)``, ``(nz, 1, 1)`` coordinate arrays."""
    x = np.asarray(xs, dtype=np.float64)[None, None, :]
    y = np.asarray(ys, dtype=np.float64)[None, :, None]
    z = np.asarray(zs, dtype=np.float64)[:, None, None]
    return x, y, z


_INF = np.inf


def _rays(origin, directions, centre) -> tuple[np.ndarray, np.ndarray]:
    """``(e (..., 3), w (3,))``: float64 unit rays and the ray origin minus ``centre``, mm."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    return np.asarray(directions, dtype=np.float64), o - np.asarray(centre, dtype=np.float64)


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


class Shape:
    """The interface of a solid primitive (see the module docstring)."""

    has_exact_chords: ClassVar[bool] = False
    """Whether :meth:`chords` is defined for the shape."""

    def chords(self, origin, directions) -> np.ndarray:
        """Chord lengths (mm) of the rays ``origin + t d`` through the solid, for any ``t``.

        Args:
            origin: ``(3,)`` ray origin (the source), mm.
            directions: ``(..., 3)`` unit ray directions.

        Returns:
            ``(...)`` chord lengths, mm.

        Raises:
            TypeError: the shape has no exact chords (``has_exact_chords`` is false).
        """
        raise TypeError(f"exact chords are defined for Sphere, Cylinder and Box shapes, got {type(self).__name__}")

    def contains(self, points: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def mask(self, xs, ys, zs) -> np.ndarray:
        """``bool (nz, ny, nx)``: the voxel centres ``(xs[i], ys[j], zs[k])`` inside the shape."""
        z, y, x = np.meshgrid(zs, ys, xs, indexing="ij")
        pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)  # (N, 3)
        return self.contains(pts).reshape(z.shape)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def volume_mm3(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def max_radius_mm(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def translated(self, offset) -> Shape:  # pragma: no cover - interface
        raise NotImplementedError

    def key(self) -> str:
        return repr(self)


@dataclass(frozen=True)
class Box(Shape):
    """A cuboid of edge lengths ``size_mm`` ``(sx, sy, sz)`` along its local axes.

    Args:
        centre_mm: ``(x, y, z)`` of the centre.
        size_mm: edge lengths along the local ``x, y, z`` axes.
        rotation: ``(3, 3)`` local -> sample frame (columns are the local axes), or ``None``.
    """

    centre_mm: tuple[float, float, float]
    size_mm: tuple[float, float, float]
    rotation: tuple | None = None

    def __post_init__(self):
        object.__setattr__(self, "centre_mm", _vec3(self.centre_mm, "Box centre_mm"))
        size = _vec3(self.size_mm, "Box size_mm")
        for s in size:
            _positive(s, "Box size_mm entry")
        object.__setattr__(self, "size_mm", size)
        object.__setattr__(self, "rotation", _rotation(self.rotation, "Box rotation"))

    def _r(self) -> np.ndarray:
        return np.eye(3) if self.rotation is None else np.array(self.rotation)

    def _corners(self) -> np.ndarray:
        half = np.array(self.size_mm) / 2
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        return np.array(self.centre_mm) + (signs * half) @ self._r().T  # (8, 3)

    def contains(self, points):
        p = np.asarray(points, dtype=np.float64) - np.array(self.centre_mm)
        local = p @ self._r()  # (N, 3): R^T (p - c) as rows
        return np.all(np.abs(local) <= np.array(self.size_mm) / 2, axis=1)

    def mask(self, xs, ys, zs):
        x, y, z = _grid(xs, ys, zs)
        cx, cy, cz = self.centre_mm
        half = np.array(self.size_mm) / 2
        if self.rotation is None:
            return (np.abs(x - cx) <= half[0]) & (np.abs(y - cy) <= half[1]) & (np.abs(z - cz) <= half[2])
        r = self._r()
        out = np.ones(np.broadcast_shapes(x.shape, y.shape, z.shape), dtype=bool)
        for i in range(3):
            out &= np.abs(r[0, i] * (x - cx) + r[1, i] * (y - cy) + r[2, i] * (z - cz)) <= half[i]
        return out

    def bounds(self):
        c = self._corners()
        return c.min(axis=0), c.max(axis=0)

    @property
    def volume_mm3(self) -> float:
        return float(np.prod(self.size_mm))

    @property
    def max_radius_mm(self) -> float:
        return float(np.linalg.norm(self._corners(), axis=1).max())

    has_exact_chords: ClassVar[bool] = True

    def chords(self, origin, directions) -> np.ndarray:
        """Chord lengths (mm) of rays through the box: the three slabs of its local axes."""
        e, w = _rays(origin, directions, self.centre_mm)
        r = np.eye(3) if self.rotation is None else np.asarray(self.rotation, dtype=np.float64)
        e_l, w_l = e @ r, w @ r  # local coordinates (columns of r are the local axes)
        lo = np.full(e.shape[:-1], -_INF)
        hi = np.full(e.shape[:-1], _INF)
        for i in range(3):
            s_lo, s_hi = _slab(np.full(e_l.shape[:-1], w_l[i]), e_l[..., i], self.size_mm[i] / 2.0)
            lo, hi = np.maximum(lo, s_lo), np.minimum(hi, s_hi)
        return np.clip(hi - lo, 0.0, None)

    def translated(self, offset) -> Box:
        return Box(tuple(np.array(self.centre_mm) + np.array(_vec3(offset, "offset"))), self.size_mm, self.rotation)


@dataclass(frozen=True)
class Cylinder(Shape):
    """A solid circular cylinder.

    Args:
        centre_mm: ``(x, y, z)`` of the centre of its axis segment.
        radius_mm: radius.
        length_mm: length along the axis.
        axis: direction of the axis (normalised here), default ``z``.
    """

    centre_mm: tuple[float, float, float]
    radius_mm: float
    length_mm: float
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        object.__setattr__(self, "centre_mm", _vec3(self.centre_mm, "Cylinder centre_mm"))
        object.__setattr__(self, "radius_mm", _positive(self.radius_mm, "Cylinder radius_mm"))
        object.__setattr__(self, "length_mm", _positive(self.length_mm, "Cylinder length_mm"))
        a = np.array(_vec3(self.axis, "Cylinder axis"))
        n = np.linalg.norm(a)
        if n == 0:
            raise SampleError(f"Cylinder axis must be non-zero, got {self.axis!r}")
        object.__setattr__(self, "axis", tuple(float(v) for v in a / n))

    def contains(self, points):
        d = np.asarray(points, dtype=np.float64) - np.array(self.centre_mm)
        a = d @ np.array(self.axis)
        r2 = np.einsum("ij,ij->i", d, d) - a * a
        return (np.abs(a) <= self.length_mm / 2) & (r2 <= self.radius_mm**2)

    def mask(self, xs, ys, zs):
        x, y, z = _grid(xs, ys, zs)
        dx, dy, dz = x - self.centre_mm[0], y - self.centre_mm[1], z - self.centre_mm[2]
        ax, ay, az = self.axis
        if (ax, ay) == (0.0, 0.0):  # along z: a disc times an interval
            return ((dx * dx + dy * dy) <= self.radius_mm**2) & (np.abs(dz) <= self.length_mm / 2)
        a = ax * dx + ay * dy + az * dz
        r2 = dx * dx + dy * dy + dz * dz - a * a
        return (np.abs(a) <= self.length_mm / 2) & (r2 <= self.radius_mm**2)

    def bounds(self):
        a = np.array(self.axis)
        ext = np.abs(a) * self.length_mm / 2 + self.radius_mm * np.sqrt(np.clip(1 - a * a, 0, 1))
        c = np.array(self.centre_mm)
        return c - ext, c + ext

    @property
    def volume_mm3(self) -> float:
        return float(np.pi * self.radius_mm**2 * self.length_mm)

    @property
    def max_radius_mm(self) -> float:
        # The farthest point lies on the rim of an end disc: at end centre e, the rim point
        # farthest from the origin is at sqrt((e.a)^2 + (|e_perp| + r)^2).
        a = np.array(self.axis)
        best = 0.0
        for sign in (-1, 1):
            e = np.array(self.centre_mm) + sign * self.length_mm / 2 * a
            along = e @ a
            perp = np.linalg.norm(e - along * a)
            best = max(best, float(np.hypot(along, perp + self.radius_mm)))
        return best

    has_exact_chords: ClassVar[bool] = True

    def chords(self, origin, directions) -> np.ndarray:
        """Chord lengths (mm) of rays through the cylinder: the tube across its axis, cut by the
        slab of its length."""
        e, w = _rays(origin, directions, self.centre_mm)
        a = np.asarray(self.axis, dtype=np.float64)
        e_a, w_a = e @ a, w @ a
        e_p = e - e_a[..., None] * a  # (..., 3) components across the axis
        w_p = w - w_a * a
        qa = np.einsum("...k,...k->...", e_p, e_p)
        qb = 2.0 * (e_p @ w_p)
        qc = w_p @ w_p - self.radius_mm**2
        disc = qb * qb - 4.0 * qa * qc
        ok = (qa > 1e-15) & (disc > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        qa_safe = np.where(ok, qa, 1.0)
        lo = np.where(ok, (-qb - sq) / (2.0 * qa_safe), np.where((qa <= 1e-15) & (qc <= 0), -_INF, _INF))
        hi = np.where(ok, (-qb + sq) / (2.0 * qa_safe), np.where((qa <= 1e-15) & (qc <= 0), _INF, -_INF))
        s_lo, s_hi = _slab(np.full(e_a.shape, w_a), e_a, self.length_mm / 2.0)
        return np.clip(np.minimum(hi, s_hi) - np.maximum(lo, s_lo), 0.0, None)

    def translated(self, offset) -> Cylinder:
        c = tuple(np.array(self.centre_mm) + np.array(_vec3(offset, "offset")))
        return Cylinder(c, self.radius_mm, self.length_mm, self.axis)


@dataclass(frozen=True)
class Sphere(Shape):
    """A solid ball of ``radius_mm`` about ``centre_mm``."""

    centre_mm: tuple[float, float, float]
    radius_mm: float

    def __post_init__(self):
        object.__setattr__(self, "centre_mm", _vec3(self.centre_mm, "Sphere centre_mm"))
        object.__setattr__(self, "radius_mm", _positive(self.radius_mm, "Sphere radius_mm"))

    def contains(self, points):
        d = np.asarray(points, dtype=np.float64) - np.array(self.centre_mm)
        return np.einsum("ij,ij->i", d, d) <= self.radius_mm**2

    def mask(self, xs, ys, zs):
        x, y, z = _grid(xs, ys, zs)
        cx, cy, cz = self.centre_mm
        return ((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) <= self.radius_mm**2

    def bounds(self):
        c = np.array(self.centre_mm)
        return c - self.radius_mm, c + self.radius_mm

    @property
    def volume_mm3(self) -> float:
        return float(4.0 / 3.0 * np.pi * self.radius_mm**3)

    @property
    def max_radius_mm(self) -> float:
        return float(np.linalg.norm(self.centre_mm) + self.radius_mm)

    has_exact_chords: ClassVar[bool] = True

    def chords(self, origin, directions) -> np.ndarray:
        """Chord lengths (mm) of rays through the ball: ``2 sqrt(R^2 - d^2)``, ``d`` the ray's
        distance from the centre."""
        e, w = _rays(origin, directions, self.centre_mm)
        t = e @ -w
        d2 = w @ w - t * t
        return 2.0 * np.sqrt(np.clip(self.radius_mm**2 - d2, 0.0, None))

    def translated(self, offset) -> Sphere:
        return Sphere(tuple(np.array(self.centre_mm) + np.array(_vec3(offset, "offset"))), self.radius_mm)


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.reshape(-1).view(np.uint8).data if a.size else b"")  # the bytes, not a copy of them
    return h.hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class VoxelShape(Shape):
    """The voxels of one label value in a labelled grid (nearest-neighbour lookup).

    A point is inside when the grid voxel whose cell contains it carries ``value``; points
    outside the grid are outside. One labelled grid gives one ``VoxelShape`` per label, all
    sharing the same (read-only) array.

    Args:
        labels: integer ``(z, y, x)`` grid.
        voxel_size_mm: ``(dz, dy, dx)``.
        centre_mm: ``(x, y, z)`` of the grid's centre.
        value: the label this shape selects.
    """

    labels: np.ndarray
    voxel_size_mm: tuple[float, float, float]
    centre_mm: tuple[float, float, float]
    value: int

    def __post_init__(self):
        lab = np.asarray(self.labels)
        if lab.ndim != 3 or not np.issubdtype(lab.dtype, np.integer):
            raise SampleError(f"a labelled grid must be an integer (z, y, x) array, got {lab.dtype} {lab.shape}")
        if not lab.flags.writeable and lab.flags.c_contiguous:
            arr = lab
        else:
            arr = np.ascontiguousarray(lab).copy()
            arr.setflags(write=False)
        object.__setattr__(self, "labels", arr)
        vs = _vec3(self.voxel_size_mm, "voxel_size_mm")
        for s in vs:
            _positive(s, "voxel_size_mm entry")
        object.__setattr__(self, "voxel_size_mm", vs)
        object.__setattr__(self, "centre_mm", _vec3(self.centre_mm, "VoxelShape centre_mm"))
        object.__setattr__(self, "value", int(self.value))
        lo, hi, count = label_extent(arr, self.value)
        if not count:
            raise SampleError(f"label {self.value} does not occur in the labelled grid")
        # Tight index bounds (z, y, x) and the voxel count, computed once.
        object.__setattr__(self, "_lo_idx", lo)
        object.__setattr__(self, "_hi_idx", hi)
        object.__setattr__(self, "_count", count)
        object.__setattr__(self, "_digest", _digest(arr))

    def __repr__(self) -> str:
        return (
            f"VoxelShape(labels=<{self.labels.dtype} {self.labels.shape} #{self._digest}>, "
            f"voxel_size_mm={self.voxel_size_mm!r}, centre_mm={self.centre_mm!r}, value={self.value})"
        )

    def key(self) -> str:
        return repr(self)

    def _origin_xyz(self) -> np.ndarray:
        """``(x, y, z)`` of the low corner of the grid."""
        nz, ny, nx = self.labels.shape
        dz, dy, dx = self.voxel_size_mm
        return np.array(self.centre_mm) - np.array([nx * dx, ny * dy, nz * dz]) / 2

    def _index(self, coord: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
        """Cell index of coordinates along xyz axis ``axis`` and whether it is inside the grid."""
        n = self.labels.shape[2 - axis]
        d = self.voxel_size_mm[2 - axis]
        idx = np.floor((coord - self._origin_xyz()[axis]) / d).astype(np.int64)
        ok = (idx >= 0) & (idx < n)
        return np.clip(idx, 0, n - 1), ok

    def contains(self, points):
        p = np.asarray(points, dtype=np.float64)
        ix, okx = self._index(p[:, 0], 0)
        iy, oky = self._index(p[:, 1], 1)
        iz, okz = self._index(p[:, 2], 2)
        return okx & oky & okz & (self.labels[iz, iy, ix] == self.value)

    def mask(self, xs, ys, zs):
        ix, okx = self._index(np.asarray(xs, dtype=np.float64), 0)
        iy, oky = self._index(np.asarray(ys, dtype=np.float64), 1)
        iz, okz = self._index(np.asarray(zs, dtype=np.float64), 2)
        sub = self.labels[np.ix_(iz, iy, ix)] == self.value  # (nz, ny, nx)
        return sub & okz[:, None, None] & oky[None, :, None] & okx[None, None, :]

    def bounds(self):
        d_xyz = np.array(self.voxel_size_mm[::-1])
        org = self._origin_xyz()
        lo = org + self._lo_idx[::-1] * d_xyz
        hi = org + (self._hi_idx[::-1] + 1) * d_xyz
        return lo, hi

    @property
    def volume_mm3(self) -> float:
        return float(self._count * np.prod(self.voxel_size_mm))

    @property
    def max_radius_mm(self) -> float:
        lo, hi = self.bounds()
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        return float(np.linalg.norm(corners, axis=1).max())

    def translated(self, offset) -> VoxelShape:
        c = tuple(np.array(self.centre_mm) + np.array(_vec3(offset, "offset")))
        return VoxelShape(self.labels, self.voxel_size_mm, c, self.value)


@dataclass(frozen=True, eq=False)
class MeshShape(Shape):
    """The interior of a closed (watertight) triangle mesh, by ray parity along ``z``.

    A point is inside when the vertical line through it crosses the surface an odd number of
    times below it. Query positions are nudged by a fixed sub-nanometre offset in ``x, y`` so that
    rays do not run exactly through mesh edges or vertices.

    Args:
        vertices: ``(n, 3)`` mm in the sample frame.
        faces: ``(F, 3)`` vertex indices.
    """

    vertices: np.ndarray
    faces: np.ndarray

    _NUDGE = (3.14159e-7, 2.71828e-7)

    def __post_init__(self):
        v = np.array(self.vertices, dtype=np.float64)
        f = np.array(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or f.size == 0:
            raise SampleError(f"a mesh needs (n, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
        if f.min() < 0 or f.max() >= len(v) or not np.all(np.isfinite(v)):
            raise SampleError("mesh faces index missing vertices or vertices are not finite")
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "_digest", _digest(v, f))
        tri = v[f]  # (F, 3 vertices, 3 coords)
        object.__setattr__(self, "_tri", tri)
        signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        object.__setattr__(self, "_volume", abs(float(signed)))

    def __repr__(self) -> str:
        return f"MeshShape(<{len(self.vertices)} vertices, {len(self.faces)} faces #{self._digest}>)"

    def _crossings(self, qx: np.ndarray, qy: np.ndarray):
        """Surface crossings of vertical lines at ``(qx[c], qy[c])``: (column index, z) arrays."""
        tri = self._tri
        cols, zs = [], []
        order = np.argsort(qx, kind="stable")
        sx = qx[order]
        for t in tri:
            x0, x1 = t[:, 0].min(), t[:, 0].max()
            a, b = np.searchsorted(sx, x0, side="left"), np.searchsorted(sx, x1, side="right")
            if b <= a:
                continue
            cand = order[a:b]
            cand = cand[(qy[cand] >= t[:, 1].min()) & (qy[cand] <= t[:, 1].max())]
            if cand.size == 0:
                continue
            (ax, ay, az), (bx, by, bz), (cx, cy, cz) = t
            det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
            if det == 0:
                continue  # a triangle seen edge-on from above adds no crossing
            px, py = qx[cand], qy[cand]
            l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / det
            l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / det
            l3 = 1 - l1 - l2
            hit = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
            if hit.any():
                cols.append(cand[hit])
                zs.append(l1[hit] * az + l2[hit] * bz + l3[hit] * cz)
        if not cols:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        return np.concatenate(cols), np.concatenate(zs)

    def _parity(self, qx, qy, qz_per_col):
        """Inside flags for query heights ``qz_per_col`` (nz, ncol) on columns ``(qx, qy)``."""
        ncol = qx.size
        col, z = self._crossings(qx + self._NUDGE[0], qy + self._NUDGE[1])
        if col.size == 0:
            return np.zeros(qz_per_col.shape, dtype=bool)
        zlo = min(z.min(), qz_per_col.min()) - 1.0
        span = max(z.max(), qz_per_col.max()) - zlo + 1.0
        keys = np.sort(col * span + (z - zlo))
        base = np.searchsorted(keys, np.arange(ncol) * span)  # (ncol,)
        q = np.arange(ncol)[None, :] * span + (qz_per_col - zlo)  # (nz, ncol)
        below = np.searchsorted(keys, q.ravel()).reshape(q.shape) - base[None, :]
        return (below % 2) == 1

    def contains(self, points):
        p = np.asarray(points, dtype=np.float64)
        lo, hi = self.bounds()
        out = np.zeros(len(p), dtype=bool)
        sel = np.nonzero(np.all((p >= lo) & (p <= hi), axis=1))[0]
        if sel.size:
            out[sel] = self._parity(p[sel, 0], p[sel, 1], p[sel, 2][None, :])[0]
        return out

    def mask(self, xs, ys, zs):
        xs = np.asarray(xs, dtype=np.float64)
        ys = np.asarray(ys, dtype=np.float64)
        zs = np.asarray(zs, dtype=np.float64)
        gx = np.broadcast_to(xs[None, :], (ys.size, xs.size)).ravel()  # (ny * nx,)
        gy = np.broadcast_to(ys[:, None], (ys.size, xs.size)).ravel()
        qz = np.broadcast_to(zs[:, None], (zs.size, gx.size))
        return self._parity(gx, gy, qz).reshape(zs.size, ys.size, xs.size)

    def bounds(self):
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def volume_mm3(self) -> float:
        return self._volume

    @property
    def max_radius_mm(self) -> float:
        return float(np.linalg.norm(self.vertices, axis=1).max())

    def translated(self, offset) -> MeshShape:
        return MeshShape(self.vertices + np.array(_vec3(offset, "offset")), self.faces)

    def key(self) -> str:
        return repr(self)
