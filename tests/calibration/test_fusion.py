"""fusion: the exact pose Jacobian against central differences of OpenCV's projection."""

import cv2
import numpy as np

from ctgym.calibration import camera_for
from ctgym.calibration.fusion import pose_jacobian, project, rotation_exp
from ctgym.geometry import rotation_from_direction


def test_pose_jacobian_equals_central_differences(scanner):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, size=(9, 3))
    for binning in (1, 4):
        cam = camera_for(scanner, binning)
        rot, t = rotation_from_direction(rng.normal(size=3), rng.uniform(0, 2 * np.pi)), rng.normal(size=3) * 3.0
        jac = pose_jacobian(cam, pts, rot, t)  # (2N, 6)
        h = np.array([1e-6] * 3 + [1e-4] * 3)  # rad, mm
        fd = np.empty_like(jac)
        for k in range(6):
            step = np.zeros(6)
            step[k] = h[k]
            plus = project(cam, pts, rotation_exp(step[:3]) @ rot, t + step[3:])
            minus = project(cam, pts, rotation_exp(-step[:3]) @ rot, t - step[3:])
            fd[:, k] = ((plus - minus) / (2 * h[k])).reshape(-1)
        # px per rad reaches ~1e2 at this magnification; central differences are good to ~1e-7 of it
        np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6 * np.abs(fd).max())
        # rows then columns interleaved per point: a pure column shift moves only the odd entries
        assert np.abs(jac[0::2, 4]).max() < 1e-3 * np.abs(jac[1::2, 4]).max()


def test_project_is_opencvs_pinhole(scanner):
    rng = np.random.default_rng(4)
    for binning in (1, 4):
        cam = camera_for(scanner, binning)
        rot, t = rotation_from_direction(rng.normal(size=3), 0.7), rng.normal(size=3) * 3.0
        pts = rng.uniform(-30, 30, size=(10, 3))
        rvec, tvec = cam.pose_to_opencv(rot, t)
        ref = cam.to_pixels(cv2.projectPoints(pts, rvec, tvec, cam.matrix, None)[0].reshape(-1, 2))
        np.testing.assert_allclose(project(cam, pts, rot, t), ref, rtol=0, atol=1e-9)
