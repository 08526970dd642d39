"""ctgym: a Gymnasium environment for learned pose selection in robotic X-ray CT."""

from ctgym.envs import register_envs
from ctgym.errors import CalibrationError, ConfigError, CtGymError, GeometryError, RobotError, SampleError
from ctgym.geometry import ConeBeamGeometry, ScannerSetup, VolumeGeometry

__version__ = "0.1.0"

register_envs()

__all__ = [
    "CtGymError",
    "ConfigError",
    "SampleError",
    "GeometryError",
    "CalibrationError",
    "RobotError",
    "VolumeGeometry",
    "ConeBeamGeometry",
    "ScannerSetup",
    "__version__",
]
