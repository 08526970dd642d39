"""A cone-beam view as an OpenCV pinhole camera, and exact projections of points and spheres.

A flat-panel cone-beam view is a pinhole camera: camera centre = source, image plane = detector,
focal length = source-to-detector distance in pixels, principal point = foot of the perpendicular
from the source on the detector.

Frames (derived, not assumed, in :func:`camera_for`; see the test of the hand derivation):

* scanner (lab): beam along ``+x``, detector columns along ``+y``, rows along ``-z``;
* OpenCV camera: ``x`` right, ``y`` down, ``z`` forward (along the beam).

Columns along ``+y`` and rows along ``-z`` span the detector with ``u x v`` pointing back at the
source, so the detector image *as indexed* is the mirror image of what a camera at the source sees.
OpenCV's camera is right-handed, so the column axis is flipped: image ``x = (cols - 1) - col``,
``y = row``. With that flip the camera rotation (lab -> camera) is the proper rotation
``[[0, -1, 0], [0, 0, -1], [1, 0, 0]]`` and ``K = [[f, 0, (cols-1)/2], [0, f, (rows-1)/2], [0, 0, 1]]``
with ``f = sdd / pixel``.

Detector coordinates in this package are ``(row, col)`` pairs in pixels (pixel centres at integers,
as in ``ConeBeamGeometry``); OpenCV image points are ``(x, y)``. The two are only converted by
:meth:`PinholeCamera.to_image_points` / :meth:`PinholeCamera.to_pixels`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import scipy.linalg

from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, ScannerSetup

__all__ = [
    "PinholeCamera",
    "camera_for",
    "project_points",
    "shadow_ellipses",
]


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """The OpenCV pinhole model of one scanner view.

    Attributes:
        matrix: ``(3, 3)`` camera matrix ``K`` (pixels).
        rotation: ``(3, 3)`` lab -> camera rotation (proper, det +1).
        source_mm: ``(3,)`` camera centre (the source) in the lab frame.
        flip_cols: whether image ``x = (cols - 1) - col`` (else ``x = col``); image ``y = row``.
        det_shape: ``(rows, cols)`` of the detector at this camera's binning.
    """

    matrix: np.ndarray
    rotation: np.ndarray
    source_mm: np.ndarray
    flip_cols: bool
    det_shape: tuple[int, int]

    def to_image_points(self, rc) -> np.ndarray:
        """Detector ``(row, col)`` pixels ``(N, 2)`` -> OpenCV image points ``(x, y)`` ``(N, 2)``."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        x = (self.det_shape[1] - 1) - rc[:, 1] if self.flip_cols else rc[:, 1]
        return np.stack([x, rc[:, 0]], axis=1)

    def to_pixels(self, xy) -> np.ndarray:
        """OpenCV image points ``(x, y)`` ``(N, 2)`` -> detector ``(row, col)`` ``(N, 2)``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = (self.det_shape[1] - 1) - xy[:, 0] if self.flip_cols else xy[:, 0]
        return np.stack([xy[:, 1], col], axis=1)

    def pose_to_opencv(self, rotation, translation_mm) -> tuple[np.ndarray, np.ndarray]:
        """Sample pose (``R`` sample -> lab, ``t`` mm) -> OpenCV ``(rvec (3,), tvec (3,))``.

        ``p_cam = Rc (R p + t - src)``, so the object -> camera rotation is ``Rc R`` and the
        translation ``Rc (t - src)``.
        """
        r_obj = self.rotation @ np.asarray(rotation, dtype=np.float64)
        tvec = self.rotation @ (np.asarray(translation_mm, dtype=np.float64).reshape(3) - self.source_mm)
        rvec, _ = cv2.Rodrigues(r_obj)
        return rvec.reshape(3), tvec

    def pose_from_opencv(self, rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV ``(rvec, tvec)`` -> sample pose ``(R (3, 3) sample -> lab, t (3,) mm)``."""
        r_obj, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        rotation = self.rotation.T @ r_obj
        translation = self.rotation.T @ np.asarray(tvec, dtype=np.float64).reshape(3) + self.source_mm
        return rotation, translation


@lru_cache(maxsize=16)
def camera_for(scanner: ScannerSetup, binning: int = 1) -> PinholeCamera:
    """The pinhole camera of ``scanner``'s view at ``binning`` (1: raw detector pixels).

    Derived from the lab-frame view vectors of :meth:`ScannerSetup.lab_views`: the ray through
    pixel ``(r, c)`` is ``A (c, r, 1)^T`` with ``A = [u, v, det - src - cc u - rc v]``, so pixels
    are ``A^-1 (X - src)`` up to scale; the column flip makes that map orientation-preserving, and
    an RQ decomposition splits it into ``K`` (positive diagonal) and the lab -> camera rotation.

    Raises:
        GeometryError: the detector pixels are skewed (no OpenCV camera has skew).
    """
    src, det, u, v = (a[0] for a in scanner.lab_views(1, binning))
    rows, cols = scanner.det_rows // binning, scanner.det_cols // binning
    rc0, cc0 = (rows - 1) / 2.0, (cols - 1) / 2.0
    a = np.stack([u, v, det - src - cc0 * u - rc0 * v], axis=1)  # (3, 3) columns
    p = np.linalg.inv(a)  # lab ray -> homogeneous (c, r, 1)
    flip = np.linalg.det(p) < 0
    if flip:
        p = np.array([[-1.0, 0.0, cols - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ p
    k, q = scipy.linalg.rq(p)
    signs = np.diag(np.sign(np.diag(k)))
    k, q = k @ signs, signs @ q
    k = k / k[2, 2]
    if abs(k[0, 1]) > 1e-9 * abs(k[0, 0]):
        raise GeometryError(f"detector pixels are skewed (K[0, 1] = {k[0, 1]:.3g}); OpenCV cameras need square axes")
    k[0, 1] = 0.0
    assert np.linalg.det(q) > 0, "the column flip must make the camera rotation proper"
    k.setflags(write=False)
    q.setflags(write=False)
    src = src.copy()
    src.setflags(write=False)
    return PinholeCamera(matrix=k, rotation=q, source_mm=src, flip_cols=bool(flip), det_shape=(rows, cols))


def _view_frame(geom: ConeBeamGeometry, view: int) -> tuple[np.ndarray, np.ndarray]:
    """Source ``(3,)`` and ``A (3, 3)`` with the ray through pixel ``(r, c)`` = ``A (r, c, 1)^T``."""
    rows, cols = geom.det_shape
    s, d, u, v = geom.src[view], geom.det[view], geom.u[view], geom.v[view]
    a = np.stack([v, u, d - s - (rows - 1) / 2.0 * v - (cols - 1) / 2.0 * u], axis=1)
    return s, a


def project_points(geom: ConeBeamGeometry, points_mm) -> np.ndarray:
    """Exact cone-beam projections of sample-frame points, straight from the ``cone_vec`` vectors.

    Args:
        geom: ``V`` views.
        points_mm: ``(N, 3)`` points ``(x, y, z)`` in the sample frame.

    Returns:
        ``(V, N, 2)`` detector ``(row, col)`` of each point's ray hit, pixels.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(geom), pts.shape[0], 2))
    for i in range(len(geom)):
        s, a = _view_frame(geom, i)
        h = np.linalg.solve(a, (pts - s).T)  # (3, N) homogeneous (r, c, 1)
        if np.any(h[2] <= 0):
            raise GeometryError("a point lies behind the source of a view; it has no projection")
        out[i] = (h[:2] / h[2]).T
    return out


def shadow_ellipses(geom: ConeBeamGeometry, centres_mm, radius_mm: float, view: int = 0):
    """The exact shadows of spheres on the detector: conics of the cones tangent to them.

    The rays ``e`` from the source that touch a sphere of radius ``R`` at distance ``D`` (unit
    direction ``w``) satisfy ``(e.w)^2 = cos^2(a) |e|^2`` with ``sin a = R / D``. With
    ``e = A q``, ``q = (r, c, 1)``, the shadow is ``q^T Q q >= 0``, ``Q = A^T (w w^T - cos^2 a I) A``.

    Args:
        geom: the view (``view`` selects one of several).
        centres_mm: ``(N, 3)`` sphere centres in the sample frame.
        radius_mm: sphere radius.

    Returns:
        ``(centre_rc (N, 2), semi_axes_px (N, 2) major then minor, conics (N, 3, 3))``. The ellipse
        centre is *not* the projection of the sphere centre; the offset grows with the cone angle.
    """
    c = np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3)
    s, a = _view_frame(geom, view)
    to_c = c - s  # (N, 3)
    dist = np.linalg.norm(to_c, axis=1)
    if np.any(dist <= radius_mm):
        raise GeometryError(f"a sphere of radius {radius_mm} mm contains the source; it has no shadow")
    w = to_c / dist[:, None]
    cos2 = 1.0 - (radius_mm / dist) ** 2
    m = np.einsum("ni,nj->nij", w, w) - cos2[:, None, None] * np.eye(3)  # (N, 3, 3)
    q = np.einsum("ki,nkl,lj->nij", a, m, a)  # (N, 3, 3)
    q22, q2 = q[:, :2, :2], q[:, :2, 2]
    centre = -np.linalg.solve(q22, q2[..., None])[..., 0]  # (N, 2)
    k = q[:, 2, 2] + np.einsum("ni,ni->n", q2, centre)
    eig = np.linalg.eigvalsh(-q22 / k[:, None, None])  # ascending: major axis first
    if np.any(eig <= 0):
        raise GeometryError("a sphere's shadow is not an ellipse (it reaches the detector's horizon)")
    return centre, 1.0 / np.sqrt(eig), q
