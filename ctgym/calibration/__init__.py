"""Geometric calibration: the pose of each view from the calibration spheres in the holder.

``calibrate(image, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics) -> CalibratedPose``
(:mod:`ctgym.calibration.pose`), built on the pinhole model of a cone-beam view
(:mod:`ctgym.calibration.camera`), OpenCV sphere detection (:mod:`ctgym.calibration.blobs`), exact templates
(:mod:`ctgym.calibration.templates`) and model-based shadow fits
(:mod:`ctgym.calibration.shadow_fit`), the shadows' exact beam hardening given the scanner's spectrum
(:mod:`ctgym.calibration.hardening`), exact chords of the holder's primitives
(:mod:`ctgym.samples.chords`) and the fusion with the commanded pose
(:mod:`ctgym.calibration.fusion`). ``calibrated_or_commanded`` makes ``cfg.enabled`` explicit.
"""

from ctgym.calibration.blobs import Blobs, detect_blobs, match_blobs
from ctgym.calibration.bound import PoseBound, arm_prior, pose_bound
from ctgym.calibration.camera import PinholeCamera, camera_for, project_points, shadow_ellipses
from ctgym.calibration.pose import CalibratedPose, SphereHolder, calibrate, calibrated_or_commanded

__all__ = [
    "Blobs",
    "CalibratedPose",
    "PinholeCamera",
    "PoseBound",
    "SphereHolder",
    "arm_prior",
    "calibrate",
    "calibrated_or_commanded",
    "camera_for",
    "detect_blobs",
    "match_blobs",
    "pose_bound",
    "project_points",
    "shadow_ellipses",
]
