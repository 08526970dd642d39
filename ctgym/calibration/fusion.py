"""The sample pose from the spheres *and* the arm: a Gaussian fusion of image and commanded pose.

The arm's reported pose is a measurement too, with the error of ``RobotConfig.pose_error_*``
(about 0.1 deg and 0.2 mm per axis). Where the spheres pin the pose down better than that (most
rotations, the translation across the beam) the image wins; where they do not (the translation
along the beam, which only the magnification reveals, or a view with few usable spheres) the
arm's pose keeps the estimate from wandering. :func:`fuse` minimises

    sum_i |proj_i(pose) - obs_i|^2 / s_i^2  +  |w|^2 / s_rot^2  +  |t - t_cmd|^2 / s_t^2

by Gauss-Newton, ``w`` the rotation vector (lab frame) from the commanded rotation, starting
from the image-only pose of ``cv2.solvePnP``. Local parametrisation of a pose: ``R' = exp([w]) R``,
``t' = t + d`` (lab frame, radians and mm).
"""

from __future__ import annotations

import cv2
import numpy as np

from ctgym.calibration.camera import PinholeCamera

__all__ = ["fuse", "pose_jacobian", "project", "rotation_exp", "rotation_vector"]


def rotation_vector(rotation) -> np.ndarray:
    """The axis-angle vector ``(3,)`` (radians) of a rotation matrix."""
    rvec, _ = cv2.Rodrigues(np.asarray(rotation, dtype=np.float64))
    return rvec.reshape(3)


def rotation_exp(w) -> np.ndarray:
    """The rotation ``exp([w]x)`` ``(3, 3)`` of a rotation vector ``w`` ``(3,)``, radians: the
    local parametrisation ``R' = exp([w]) R`` of this module (and of ``bound``)."""
    r, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return r


def project(cam: PinholeCamera, points_mm, rotation, translation_mm) -> np.ndarray:
    """Detector ``(row, col)`` ``(N, 2)`` of sample-frame points for the pose ``(R, t)``: OpenCV's
    pinhole model (``cv2.projectPoints`` without distortion), in NumPy."""
    return cam.to_pixels(_image_points(cam, points_mm, rotation, translation_mm)[0])


def _image_points(cam: PinholeCamera, points_mm, rotation, translation_mm):
    """OpenCV image points ``(N, 2)`` ``K (c_x / c_z, c_y / c_z)``, and the lab-frame ``R p``
    ``(N, 3)`` and camera-frame ``c = Rc (R p + t - src)`` ``(N, 3)`` they come from."""
    rp = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3) @ np.asarray(rotation, dtype=np.float64).T
    c = (rp + np.asarray(translation_mm, dtype=np.float64).reshape(3) - cam.source_mm) @ cam.rotation.T
    xy = (c[:, :2] / c[:, 2:3]) @ cam.matrix[:2, :2].T + cam.matrix[:2, 2]
    return xy, rp, c


def pose_jacobian(cam: PinholeCamera, points_mm, rotation, translation_mm) -> np.ndarray:
    """``(2N, 6)`` derivative of the projections (rows, then columns interleaved per point) with
    respect to ``(w, d)``: a small lab-frame rotation (radians) and translation (mm)."""
    return _projection_and_jacobian(cam, points_mm, rotation, translation_mm)[1]


def _projection_and_jacobian(cam: PinholeCamera, points_mm, rotation, translation_mm):
    """The projections ``(N, 2)`` (as :func:`project`) and their exact :func:`pose_jacobian`.

    A lab point ``X = R p + t`` moves by ``w x (R p) + d``; its camera coordinates
    ``c = Rc (X - src)`` project to ``K (c_x / c_z, c_y / c_z, 1)``.
    """
    xy, rp, c = _image_points(cam, points_mm, rotation, translation_mm)
    n = len(rp)
    d_x = np.zeros((n, 3, 6))  # dX / d(w, d), lab frame: -[R p]x then the identity
    d_x[:, 0, 1], d_x[:, 0, 2] = rp[:, 2], -rp[:, 1]
    d_x[:, 1, 0], d_x[:, 1, 2] = -rp[:, 2], rp[:, 0]
    d_x[:, 2, 0], d_x[:, 2, 1] = rp[:, 1], -rp[:, 0]
    d_x[:, 0, 3] = d_x[:, 1, 4] = d_x[:, 2, 5] = 1.0
    d_c = cam.rotation @ d_x  # (N, 3, 6)
    z = c[:, 2:3]
    d_xy = cam.matrix[:2, :2] @ ((d_c[:, :2] - (c[:, :2] / z)[:, :, None] * d_c[:, 2:3]) / z[:, :, None])  # (N, 2, 6)
    out = np.empty((n, 2, 6))  # (row, col) per point
    out[:, 0] = d_xy[:, 1]
    out[:, 1] = -d_xy[:, 0] if cam.flip_cols else d_xy[:, 0]
    return cam.to_pixels(xy), out.reshape(2 * n, 6)


def fuse(
    cam: PinholeCamera,
    points_mm,
    obs_rc,
    sigma_px,
    rotation,
    translation_mm,
    rotation_cmd,
    translation_cmd_mm,
    prior_rad: float | None,
    prior_mm: float | None,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The maximum a-posteriori pose and its ``(6, 6)`` covariance (``w`` rad, ``d`` mm).

    Args:
        cam: the view's camera.
        points_mm: ``(N, 3)`` sphere centres, sample frame.
        obs_rc: ``(N, 2)`` measured centres, pixels.
        sigma_px: ``(N,)`` their standard errors per axis, pixels.
        rotation, translation_mm: the starting pose (the image-only solution).
        rotation_cmd, translation_cmd_mm: the commanded pose, the prior's mean.
        prior_rad, prior_mm: the prior's standard deviations per axis; ``None`` for no prior
            (then this only refines the image-only pose and returns its covariance).
        iterations: Gauss-Newton steps (the start is the image-only pose, near the optimum: the
            second step's update is below 1e-6 of the first's).
    """
    obs = np.asarray(obs_rc, dtype=np.float64).reshape(-1)
    wts = np.repeat(np.asarray(sigma_px, dtype=np.float64) ** -2.0, 2)  # (2N,)
    prec = np.zeros((6, 6))
    if prior_rad is not None and prior_mm is not None:
        prec = np.diag([prior_rad**-2.0] * 3 + [prior_mm**-2.0] * 3)
    rot = np.asarray(rotation, dtype=np.float64)
    trans = np.asarray(translation_mm, dtype=np.float64).reshape(3)
    r_cmd = np.asarray(rotation_cmd, dtype=np.float64)
    t_cmd = np.asarray(translation_cmd_mm, dtype=np.float64).reshape(3)
    cov = np.eye(6)
    for _ in range(iterations):
        proj, jac = _projection_and_jacobian(cam, points_mm, rot, trans)
        res = proj.reshape(-1) - obs  # (2N,)
        prior_res = np.concatenate([rotation_vector(rot @ r_cmd.T), trans - t_cmd])  # the pose minus the prior mean
        cov = np.linalg.inv(jac.T @ (wts[:, None] * jac) + prec)  # the inverse Hessian (6 x 6, well conditioned)
        step = -cov @ (jac.T @ (wts * res) + prec @ prior_res)
        rot, trans = rotation_exp(step[:3]) @ rot, trans + step[3:]
        if np.abs(step).max() < 1e-7:  # rad, mm: 6e-6 deg, 0.1 um
            break
    return rot, trans, cov
