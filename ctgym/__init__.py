"""ctgym: a Gymnasium environment for learned pose selection in robotic X-ray CT."""

from ctgym.envs import register_envs
from ctgym.errors import CalibrationError, ConfigError, CtGymError, GeometryError, RobotError, SampleError
from ctgym.geometry import ConeBeamGeometry, ScannerSetup, VolumeGeometry

__version__ = "0.1.0"

register_envs()

__all__ = [
    "CalibrationError",
    "ConeBeamGeometry",
    "ConfigError",
    "CtGymError",
    "GeometryError",
    "RobotError",
    "SampleError",
    "ScannerSetup",
    "VolumeGeometry",
    "__version__",
]
