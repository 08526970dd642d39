"""``Part``: one primitive of a sample or holder (a shape, a material, a role)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ctgym.errors import SampleError
from ctgym.samples.materials import get_material
from ctgym.samples.shapes import Shape

__all__ = ["Part"]


@dataclass(frozen=True)
class Part:
    """One primitive of a sample.

    Args:
        shape: the solid (``Box``, ``Cylinder``, ``Sphere``, ``VoxelShape``, ``MeshShape``).
        material: a name of the material table; ``"air"`` cuts a hole into earlier parts.
        role: ``"sample"`` or ``"holder"``.
        bounded: whether the part counts towards ``bounding_radius_mm``; ``False`` only for
            the holder's stem, which runs out of the field of view towards the gripper.
    """

    shape: Shape
    material: str
    role: Literal["sample", "holder"] = "sample"
    bounded: bool = True

    def __post_init__(self):
        if not isinstance(self.shape, Shape):
            raise SampleError(
                "a part's shape must be a Box, Cylinder, Sphere, VoxelShape or MeshShape, "
                f"got {type(self.shape).__name__}"
            )
        get_material(self.material)
        if self.role not in ("sample", "holder"):
            raise SampleError(f"a part's role must be 'sample' or 'holder', got {self.role!r}")
