"""Volume and cone-beam projection geometry, the scanner set-up, and pose <-> geometry.

Conventions (see ``docs/conventions.md``):

* millimetres everywhere; 3-vectors are ``(x, y, z)``; volumes are indexed ``(z, y, x)``.
* ``ConeBeamGeometry`` follows ASTRA's ``cone_vec``: per view the source ``src``, the detector
  centre ``det``, and the pixel vectors ``u`` (pixel (r, c) -> (r, c+1)) and ``v``
  ((r, c) -> (r+1, c)), all in the sample frame.
* The scanner (lab) frame has the isocentre at its origin, the beam along ``+x`` (source at
  ``x = -sod``, detector at ``x = sdd - sod``), ``z`` up. Detector columns run along ``+y``,
  rows run along ``-z`` (row 0 is the top of the image).
* A sample pose is a rotation ``R`` (sample frame -> lab frame) and a translation ``t`` (the
  sample origin in the lab, mm): ``p_lab = R @ p_sample + t``. The beam direction seen from the
  sample is ``d = R.T @ (1, 0, 0)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ctgym.errors import GeometryError

__all__ = [
    "BEAM_AXIS",
    "ConeBeamGeometry",
    "ScannerSetup",
    "VolumeGeometry",
    "direction_from_rotation",
    "rotation_angle_deg",
    "rotation_from_direction",
    "rotation_matrix",
]

BEAM_AXIS = np.array([1.0, 0.0, 0.0])
"""The beam direction in the scanner frame (source -> detector)."""


def _as_triple(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise GeometryError(f"{name} must be a positive float or a (dz, dy, dx) triple, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class VolumeGeometry:
    """A voxel grid centred on the sample origin.

    Voxel ``(k, j, i)`` has its centre at ``x = (i - (nx-1)/2) dx``, ``y = (j - (ny-1)/2) dy``,
    ``z = (k - (nz-1)/2) dz`` in mm.

    Args:
        shape: ``(nz, ny, nx)`` voxels.
        voxel_size: mm, a float or a ``(dz, dy, dx)`` triple.
    """

    shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float]

    def __init__(self, shape: Sequence[int], voxel_size: float | Sequence[float]):
        shp = tuple(int(s) for s in shape)
        if len(shp) != 3 or any(s <= 0 for s in shp) or any(s != v for s, v in zip(shp, shape, strict=True)):
            raise GeometryError(f"shape must be three positive integers (nz, ny, nx), got {shape!r}")
        object.__setattr__(self, "shape", shp)
        object.__setattr__(self, "voxel_size", _as_triple(voxel_size, "voxel_size"))

    def __repr__(self) -> str:
        return f"VolumeGeometry(shape={self.shape!r}, voxel_size={self.voxel_size!r})"

    @classmethod
    def cube(cls, n: int, extent_mm: float) -> VolumeGeometry:
        """An ``n^3`` grid spanning ``extent_mm`` along each axis."""
        return cls((n, n, n), extent_mm / n)

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """Edge lengths ``(z, y, x)`` in mm."""
        return tuple(n * d for n, d in zip(self.shape, self.voxel_size, strict=True))  # type: ignore[return-value]

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.voxel_size))

    def axis_mm(self, axis: str) -> np.ndarray:
        """Voxel-centre coordinates along ``'x'``, ``'y'`` or ``'z'``, in mm."""
        idx = {"z": 0, "y": 1, "x": 2}[axis]
        n, d = self.shape[idx], self.voxel_size[idx]
        return (np.arange(n) - (n - 1) / 2.0) * d

    def refined(self, factor: int) -> VolumeGeometry:
        """The same extent on a grid ``factor`` times finer along every axis."""
        if int(factor) != factor or factor < 1:
            raise GeometryError(f"refinement factor must be a positive integer, got {factor!r}")
        f = int(factor)
        return VolumeGeometry(tuple(n * f for n in self.shape), tuple(d / f for d in self.voxel_size))

    def centres_mm(self) -> np.ndarray:
        """All voxel centres as ``(nz, ny, nx, 3)`` ``(x, y, z)`` mm, float64."""
        z, y, x = np.meshgrid(self.axis_mm("z"), self.axis_mm("y"), self.axis_mm("x"), indexing="ij")
        return np.stack([x, y, z], axis=-1)


def _vec_array(a, name: str) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (V, 3), got {np.shape(a)}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} contains non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ConeBeamGeometry:
    """Per-view cone-beam geometry in ASTRA's ``cone_vec`` convention (mm, sample frame).

    Pixel ``(r, c)`` has its centre at ``det + (c - (cols-1)/2) u + (r - (rows-1)/2) v``.

    Args:
        src: ``(V, 3)`` source positions.
        det: ``(V, 3)`` detector centres.
        u: ``(V, 3)`` column step vectors (one pixel along a row).
        v: ``(V, 3)`` row step vectors (one pixel down a column).
        det_shape: ``(rows, cols)``.
    """

    src: np.ndarray
    det: np.ndarray
    u: np.ndarray
    v: np.ndarray
    det_shape: tuple[int, int]

    def __init__(self, src, det, u, v, det_shape: Sequence[int]):
        arrays = {n: _vec_array(a, n) for n, a in (("src", src), ("det", det), ("u", u), ("v", v))}
        n_views = {a.shape[0] for a in arrays.values()}
        if len(n_views) != 1:
            raise GeometryError(f"src, det, u, v must have the same number of views, got {sorted(n_views)}")
        shp = tuple(int(s) for s in det_shape)
        if len(shp) != 2 or any(s <= 0 for s in shp):
            raise GeometryError(f"det_shape must be (rows, cols) positive integers, got {det_shape!r}")
        if not (arrays["u"].any(axis=1).all() and arrays["v"].any(axis=1).all()):  # a zero row: no pixel
            raise GeometryError("detector pixel vectors u and v must be non-zero")
        for n, a in arrays.items():
            object.__setattr__(self, n, a)
        object.__setattr__(self, "det_shape", shp)

    def __repr__(self) -> str:
        def lst(a):
            # Python's float repr is the shortest string that reads back to the same double;
            # np.array2string(precision=17) keeps 17 *fractional* digits and loses small values.
            return repr(a.tolist())

        return (
            f"ConeBeamGeometry(src={lst(self.src)}, det={lst(self.det)}, u={lst(self.u)}, "
            f"v={lst(self.v)}, det_shape={self.det_shape!r})"
        )

    def __eq__(self, other) -> bool:
        if not isinstance(other, ConeBeamGeometry):
            return NotImplemented
        return self.det_shape == other.det_shape and all(
            np.array_equal(getattr(self, n), getattr(other, n)) for n in ("src", "det", "u", "v")
        )

    def __len__(self) -> int:
        return self.src.shape[0]

    @property
    def n_views(self) -> int:
        return self.src.shape[0]

    def __getitem__(self, index) -> ConeBeamGeometry:
        """Select views by an int, slice, index array or boolean mask; always returns a geometry."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return ConeBeamGeometry(self.src[index], self.det[index], self.u[index], self.v[index], self.det_shape)

    @staticmethod
    def concatenate(geoms: Sequence[ConeBeamGeometry]) -> ConeBeamGeometry:
        """Join the views of several geometries with the same detector shape."""
        if not geoms:
            raise GeometryError("cannot concatenate an empty list of geometries")
        shapes = {g.det_shape for g in geoms}
        if len(shapes) != 1:
            raise GeometryError(f"cannot concatenate geometries with detector shapes {sorted(shapes)}")
        return ConeBeamGeometry(
            *(np.concatenate([getattr(g, n) for g in geoms]) for n in ("src", "det", "u", "v")),
            det_shape=geoms[0].det_shape,
        )

    def to_astra_vec(self) -> np.ndarray:
        """``(V, 12)`` rows ``(srcX, srcY, srcZ, dX, dY, dZ, uX, uY, uZ, vX, vY, vZ)``."""
        return np.concatenate([self.src, self.det, self.u, self.v], axis=1)

    @classmethod
    def from_astra_vec(cls, vectors, det_shape: Sequence[int]) -> ConeBeamGeometry:
        vec = np.asarray(vectors, dtype=np.float64)
        if vec.ndim != 2 or vec.shape[1] != 12:
            raise GeometryError(f"ASTRA cone_vec rows must have shape (V, 12), got {vec.shape}")
        return cls(vec[:, 0:3], vec[:, 3:6], vec[:, 6:9], vec[:, 9:12], det_shape)

    @classmethod
    def circular(
        cls,
        *,
        n_views: int,
        sod_mm: float,
        sdd_mm: float,
        det_shape: Sequence[int],
        pixel_mm: float,
        arc_rad: float = 2 * np.pi,
        tilt_rad: float = 0.0,
    ) -> ConeBeamGeometry:
        """A circular trajectory about the sample ``z`` axis, ``n_views`` equal steps over ``arc_rad``.

        ``tilt_rad`` tilts the orbit plane (rotation about the sample ``y`` axis), so the
        orbit can also be laid in other great circles.
        """
        if n_views < 1:
            raise GeometryError(f"n_views must be >= 1, got {n_views}")
        scanner = ScannerSetup(
            sod_mm=sod_mm, sdd_mm=sdd_mm, det_rows=det_shape[0], det_cols=det_shape[1], pixel_mm=pixel_mm
        )
        angles = np.arange(n_views) * (arc_rad / n_views)
        ct, st = np.cos(tilt_rad), np.sin(tilt_rad)
        tilt = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
        rots = []
        for a in angles:
            # The sample turns by -a about its z axis, so the source orbits by +a in the sample frame.
            ca, sa = np.cos(a), np.sin(a)
            rz = np.array([[ca, sa, 0], [-sa, ca, 0], [0, 0, 1]])
            rots.append(rz @ tilt.T)
        return scanner.geometry(np.stack(rots), np.zeros((n_views, 3)))


@dataclass(frozen=True)
class ScannerSetup:
    """The fixed source and flat-panel detector.

    Args:
        sod_mm: source to isocentre distance.
        sdd_mm: source to detector distance.
        det_rows, det_cols: unbinned detector pixels.
        pixel_mm: unbinned pixel pitch.
        binning: pixels binned ``binning x binning`` before use.
    """

    sod_mm: float
    sdd_mm: float
    det_rows: int
    det_cols: int
    pixel_mm: float
    binning: int = 1

    def __post_init__(self):
        if not (0 < self.sod_mm < self.sdd_mm):
            raise GeometryError(f"need 0 < sod_mm < sdd_mm, got sod_mm={self.sod_mm}, sdd_mm={self.sdd_mm}")
        if self.pixel_mm <= 0:
            raise GeometryError(f"pixel_mm must be > 0, got {self.pixel_mm}")
        if self.binning < 1 or self.det_rows % self.binning or self.det_cols % self.binning:
            raise GeometryError(
                f"binning must be a positive divisor of det_rows={self.det_rows} and det_cols={self.det_cols},"
                f" got {self.binning}"
            )

    def _binning(self, binning: int | None) -> int:
        b = self.binning if binning is None else int(binning)
        if b < 1 or self.det_rows % b or self.det_cols % b:
            raise GeometryError(
                f"binning must be a positive divisor of det_rows={self.det_rows} and det_cols={self.det_cols}, got {b}"
            )
        return b

    @property
    def det_shape(self) -> tuple[int, int]:
        """Binned ``(rows, cols)``."""
        return (self.det_rows // self.binning, self.det_cols // self.binning)

    @property
    def binned_pixel_mm(self) -> float:
        return self.pixel_mm * self.binning

    @property
    def magnification(self) -> float:
        return self.sdd_mm / self.sod_mm

    @property
    def fov_mm(self) -> float:
        """Width of the detector's shorter side projected back onto the isocentre plane, mm."""
        return min(self.det_shape) * self.binned_pixel_mm / self.magnification

    @property
    def fov_radius_mm(self) -> float:
        """Radius of the largest sphere about the isocentre that projects inside the detector.

        A sphere of radius ``R`` at distance ``sod`` subtends a half angle ``asin(R / sod)``; it
        must stay inside the half angle ``atan(half width / sdd)`` of the detector's shorter side.
        """
        half = min(self.det_shape) * self.binned_pixel_mm / 2
        return self.sod_mm * np.sin(np.arctan(half / self.sdd_mm))

    def lab_views(
        self, n_views: int = 1, binning: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Source, detector centre, u and v in the lab frame, each ``(n_views, 3)``.

        ``binning`` overrides the set-up's binning (1: the raw detector pixels).
        """
        p = self.pixel_mm * self._binning(binning)
        src = np.array([-self.sod_mm, 0.0, 0.0])
        det = np.array([self.sdd_mm - self.sod_mm, 0.0, 0.0])
        u = np.array([0.0, p, 0.0])
        v = np.array([0.0, 0.0, -p])
        return tuple(np.tile(a, (n_views, 1)) for a in (src, det, u, v))  # type: ignore[return-value]

    def geometry(self, rotation, translation_mm, binning: int | None = None) -> ConeBeamGeometry:
        """The ``ConeBeamGeometry`` in the sample frame for sample poses.

        Args:
            rotation: ``(3, 3)`` or ``(V, 3, 3)`` sample -> lab rotations.
            translation_mm: ``(3,)`` or ``(V, 3)`` sample origins in the lab.
            binning: detector binning of the geometry; default the set-up's, 1 for raw pixels.
        """
        b = self._binning(binning)
        rot = np.asarray(rotation, dtype=np.float64)
        if rot.ndim == 2:
            rot = rot[None]
        t = np.asarray(translation_mm, dtype=np.float64).reshape(-1, 3)
        if rot.shape[1:] != (3, 3) or t.shape[0] not in (1, rot.shape[0]):
            raise GeometryError(f"rotation must be (V, 3, 3) and translation (V, 3), got {rot.shape}, {t.shape}")
        t = np.broadcast_to(t, (rot.shape[0], 3))
        src, det, u, v = self.lab_views(rot.shape[0], b)
        # (V, 4, 3): p_sample = R^T (p_lab - t), as row vectors p_lab R; directions only rotate.
        local = np.stack([src - t, det - t, u, v], axis=1) @ rot
        return ConeBeamGeometry(*(local[:, k] for k in range(4)), det_shape=(self.det_rows // b, self.det_cols // b))


def _perpendicular(d: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit ``d``: ``z x d`` normalised, or ``x`` near the poles."""
    e = np.cross([0.0, 0.0, 1.0], d)
    n = np.linalg.norm(e)
    if n < 1e-8:
        e = np.cross(d, [0.0, 1.0, 0.0])
        n = np.linalg.norm(e)
    return e / n


def rotation_from_direction(direction, roll_rad: float = 0.0) -> np.ndarray:
    """The sample -> lab rotation whose beam, seen from the sample, runs along ``direction``.

    ``R @ direction = BEAM_AXIS``; ``roll_rad`` turns the sample about the beam. At roll 0
    the sample's ``z x direction`` maps to the lab ``y`` axis.

    Args:
        direction: ``(3,)`` beam direction in the sample frame (normalised here).
        roll_rad: roll about the beam, radians.

    Returns:
        ``(3, 3)`` rotation matrix.
    """
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        raise GeometryError(f"direction must be a non-zero finite 3-vector, got {direction!r}")
    d = d / norm
    e2 = _perpendicular(d)
    e3 = np.cross(d, e2)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    a = c * e2 + s * e3
    b = np.cross(d, a)
    return np.stack([d, a, b])  # rows: images of lab x, y, z in the sample frame


def direction_from_rotation(rotation) -> np.ndarray:
    """The beam direction in the sample frame, ``R.T @ BEAM_AXIS``."""
    return np.asarray(rotation, dtype=np.float64).T @ BEAM_AXIS


def rotation_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation by ``angle_rad`` about ``axis``."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * kx + (1 - np.cos(angle_rad)) * kx @ kx


def rotation_angle_deg(r_a, r_b) -> float:
    """Angle of the relative rotation ``r_a^T r_b``, degrees."""
    rel = np.asarray(r_a).T @ np.asarray(r_b)
    cos = np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))
