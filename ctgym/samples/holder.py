"""The sample holder: a POM base disc on a POM stem, with aluminium calibration spheres.

Every sample the package builds is mounted on ``standard_holder()``. Its design (sample frame,
mm, ``z`` up, origin at the isocentre):

* **Base disc**: POM cylinder of radius 30 mm, ``z`` from -34 to -18. Samples rest on its top
  face, ``top_z_mm = -18``, centred on the ``z`` axis. Placing the top 18 mm below the
  isocentre lets the 60 mm tall paper sample 1 (top at ``z = 42``) and the holder fit the
  50 mm bounding radius together (sample 1 reaches 46.3 mm, the disc rim 45.3 mm).
* **Stem**: POM rod of radius 5 mm along ``-z`` from the disc down to ``STEM_END_Z_MM = -95``,
  continued by an extension rod to ``grip_z_mm = -150``, where the gripper fingers hold it (the
  robot config's ``flange_to_sample_mm`` = 103.4 mm of hand + 150 mm). The extension is part of
  the robot's collision model but not of the X-ray model (a simplification: it lies 45 mm or
  more below the field of view). It must be that long so the hand and fingers stay out of the
  X-ray cone (half-width about 54 mm at the isocentre) for most viewing directions (the
  reachable fraction against the stem's length: ``docs/robot.md``). The stem leaves the 100 mm
  reconstruction cube at ``z = -50``: the simulation renders its part below the cube exactly
  (``ctgym.ct.holder_paths``), so images show the whole POM rod as the calibration's shadow
  model assumes; it is excluded from ``bounding_radius_mm``.
* **Calibration spheres**: 8 aluminium balls of radius 2.5 mm embedded in the disc, on two
  rings at different heights and radii with irregular azimuths and every sphere at its own
  height, so that no four of them are coplanar and no two views look alike: on radius 26 mm
  at azimuths 8, 97, 183, 262 deg and ``z`` -20.8, -22.6, -21.6, -23.4; on radius 20 mm at
  azimuths 47, 151, 229, 318 deg and ``z`` -29.2, -31.4, -30.2, -28.6.

  Size: a 5 mm ball casts a shadow of about 20 mm on the detector at the 4x magnification
  (sdd 1200 / sod 300), i.e. about 12 raw pixels of 1.69 mm (where calibration works) and 3
  binned pixels of 6.75 mm of the ``fast`` scale, so it stays visible after binning. Through
  its centre it attenuates like 5 mm of aluminium (about 45 % at 45 keV). All spheres lie
  within 40 mm of the isocentre, well inside the 53 mm field of view, and below the top face,
  so they never touch a sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ctgym.errors import SampleError
from ctgym.samples.part import Part
from ctgym.samples.shapes import Cylinder, Sphere

__all__ = ["GRIP_Z_MM", "HOLDER_TOP_Z_MM", "STEM_END_Z_MM", "Holder", "standard_holder"]

HOLDER_TOP_Z_MM = -18.0
"""``z`` of the face samples rest on, mm."""
STEM_END_Z_MM = -95.0
"""``z`` where the POM stem of the X-ray model ends, mm."""
GRIP_Z_MM = -150.0
"""``z`` of the stem end held by the gripper, mm. The stem is this long so that the hand stays
out of the beam for most directions (see ``ctgym.robot.reachability``)."""

_DISC_RADIUS_MM = 30.0
_DISC_BOTTOM_Z_MM = -34.0
_STEM_RADIUS_MM = 5.0
_SPHERE_RADIUS_MM = 2.5
_RINGS = (  # (ring radius mm, ((azimuth deg, z mm), ...))
    (26.0, ((8.0, -20.8), (97.0, -22.6), (183.0, -21.6), (262.0, -23.4))),
    (20.0, ((47.0, -29.2), (151.0, -31.4), (229.0, -30.2), (318.0, -28.6))),
)


@dataclass(frozen=True)
class Holder:
    """A sample holder: its parts (role ``"holder"``) and its calibration spheres.

    Args:
        name: identifier.
        parts: body parts then the sphere parts, in override order.
        sphere_centres: ``(N, 3)`` sphere centres as tuples, mm.
        sphere_radius_mm: radius of every sphere.
        sphere_material: material of the spheres.
        top_z_mm: ``z`` of the face a sample rests on.
        grip_z_mm: ``z`` of the stem end where the gripper holds the holder.
    """

    name: str
    parts: tuple[Part, ...]
    sphere_centres: tuple[tuple[float, float, float], ...]
    sphere_radius_mm: float
    sphere_material: str
    top_z_mm: float
    grip_z_mm: float

    def __post_init__(self):
        for p in self.parts:
            if p.role != "holder":
                raise SampleError(f"holder {self.name!r}: every part must have role 'holder', got {p.role!r}")
        if len(self.sphere_centres) < 4:
            raise SampleError(
                f"holder {self.name!r} needs at least 4 calibration spheres, got {len(self.sphere_centres)}"
            )

    @property
    def sphere_centres_mm(self) -> np.ndarray:
        """``(N, 3)`` float64 ``(x, y, z)`` sphere centres in the sample frame, mm (a copy)."""
        return np.array(self.sphere_centres, dtype=np.float64)

    @property
    def n_spheres(self) -> int:
        return len(self.sphere_centres)


@lru_cache(maxsize=1)
def standard_holder() -> Holder:
    """The holder every built-in, random and imported sample is mounted on (see module docstring)."""
    disc_len = HOLDER_TOP_Z_MM - _DISC_BOTTOM_Z_MM
    stem_len = _DISC_BOTTOM_Z_MM - STEM_END_Z_MM
    centres = []
    for radius, spheres in _RINGS:
        for az_deg, z in spheres:
            az = np.radians(az_deg)
            centres.append((float(radius * np.cos(az)), float(radius * np.sin(az)), float(z)))
    parts = (
        Part(Cylinder((0.0, 0.0, _DISC_BOTTOM_Z_MM + disc_len / 2), _DISC_RADIUS_MM, disc_len), "pom", "holder"),
        Part(
            Cylinder((0.0, 0.0, STEM_END_Z_MM + stem_len / 2), _STEM_RADIUS_MM, stem_len),
            "pom",
            "holder",
            bounded=False,
        ),
        *(Part(Sphere(c, _SPHERE_RADIUS_MM), "aluminium", "holder") for c in centres),
    )
    return Holder(
        name="standard",
        parts=parts,
        sphere_centres=tuple(centres),
        sphere_radius_mm=_SPHERE_RADIUS_MM,
        sphere_material="aluminium",
        top_z_mm=HOLDER_TOP_Z_MM,
        grip_z_mm=GRIP_Z_MM,
    )
