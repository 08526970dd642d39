"""The exception hierarchy of ctgym.

Every error raised at a boundary (config, sample import, geometry, calibration, CLI) is a
``CtGymError`` whose message names the bad value and what is allowed. ``assert`` is kept for
internal invariants only.
"""

from __future__ import annotations

__all__ = [
    "CalibrationError",
    "ConfigError",
    "CtGymError",
    "GeometryError",
    "NonFiniteError",
    "RobotError",
    "SampleError",
]


class CtGymError(Exception):
    """Base class of all errors ctgym raises on purpose."""


class ConfigError(CtGymError, ValueError):
    """A configuration key, type or value is not allowed."""


class SampleError(CtGymError, ValueError):
    """A sample definition or an imported sample file is malformed."""


class GeometryError(CtGymError, ValueError):
    """A volume or projection geometry is inconsistent."""


class CalibrationError(CtGymError):
    """An image could not be calibrated (too few spheres, overlap, large reprojection error)."""


class RobotError(CtGymError):
    """The robot model or a motion request is malformed."""


class NonFiniteError(CtGymError, FloatingPointError):
    """A value the environment would return (reward, observation, info) is NaN or infinite."""
