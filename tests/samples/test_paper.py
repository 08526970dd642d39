"""The paper's samples: dimensions, absorber volumes exact and at fine grids, fit."""

import numpy as np
import pytest

from ctgym.geometry import VolumeGeometry
from ctgym.samples import MAX_RADIUS_MM, get_sample


def _surface_mm2(sample):
    # absorber plates are boxes: their surface bounds the voxelisation error
    total = 0.0
    for p in sample.parts:
        if p.material in sample.absorber_materials:
            sx, sy, sz = p.shape.size_mm
            total += 2 * (sx * sy + sy * sz + sx * sz)
    return total


@pytest.mark.parametrize(
    "name, volume, grid",
    [
        ("paper-1", 6000.0, VolumeGeometry((260, 124, 160), 0.25)),
        ("paper-2", 144.0, VolumeGeometry((340, 130, 130), 0.1)),
    ],
)
def test_absorber_volume_exact_and_voxelised(name, volume, grid):
    s = get_sample(name)
    assert s.absorber_volume_mm3() == volume
    # a grid whose voxel faces fall on the plate faces reproduces the volume exactly
    assert s.absorber_mask(grid).sum() * grid.voxel_volume_mm3 == pytest.approx(volume, rel=1e-9)
    # an unaligned grid is within the voxelisation error (a band of half a voxel diagonal)
    h = grid.voxel_size[0] * 1.37
    odd = VolumeGeometry(tuple(int(n / 1.37) + 1 for n in grid.shape), h)
    err = abs(s.absorber_mask(odd).sum() * odd.voxel_volume_mm3 - volume)
    assert err <= _surface_mm2(s) * h * np.sqrt(3) / 2


def test_sample_1_dimensions():
    s = get_sample("paper-1")
    vg = VolumeGeometry.cube(200, 100.0)  # 0.5 mm
    m = s.sample_mask(vg)
    zs = vg.axis_mm("z")
    z_occ = zs[m.any(axis=(1, 2))]
    assert z_occ.max() - z_occ.min() == pytest.approx(60.0, abs=0.6)  # stacked to 60 mm
    plate = s.absorber_mask(vg)
    xs, ys = vg.axis_mm("x"), vg.axis_mm("y")
    ext = [np.ptp(a[plate.any(axis=ax)]) + 0.5 for a, ax in ((xs, (0, 1)), (ys, (0, 2)), (zs, (1, 2)))]
    assert ext == pytest.approx([4.0, 30.0, 50.0], abs=0.01)
    # the holes are air inside the objects: less object volume than the solids
    pmma = s.material_mask(vg, "pmma").sum() * vg.voxel_volume_mm3
    solid = 22 * 18 * 30 + np.pi * 16**2 * 30
    holes = np.pi * 3.5**2 * 22 + 2 * np.pi * 3**2 * 30
    assert pmma == pytest.approx(solid - holes, rel=0.02)
    assert s.bounding_radius_mm <= MAX_RADIUS_MM


def _material_at(sample, points):
    return [sample.materials[k] for k in sample.labels_at(np.array(points, dtype=float))]


def test_sample_1_layout_probes():
    s = get_sample("paper-1")
    probes = {
        (-3.5, 0.0, -3.0): "air",  # the 7 mm hole through the cube, along x
        (-3.5 + 10.9, 0.0, -3.0): "air",
        (-3.5, 0.0, -3.0 + 4.0): "pmma",
        (-3.5, 8.0, 27.0): "air",  # the two 6 mm holes in the cylinder
        (-3.5, -8.0, 40.0): "air",
        (-3.5, 0.0, 27.0): "pmma",
        (-3.5 + 15.9, 0.0, 41.9): "pmma",
        (17.5, 14.9, 31.9): "aluminium",  # the plate
        (17.5, 0.0, -17.9): "aluminium",
        (14.0, 0.0, 20.0): "air",  # the gap
        (0.0, 0.0, -18.1): "pom",  # the holder face below
    }
    assert _material_at(s, list(probes)) == list(probes.values())


def test_sample_2_layout_probes():
    s = get_sample("paper-2")
    probes = {
        (14.9, 0.0, -10.0): "pmma",  # box wall
        (13.4, 0.0, -10.0): "air",  # inside the box
        (0.0, 13.0, -17.0): "pmma",  # box floor
        (0.0, 0.0, -10.5): "aluminium",  # plate centre
        (0.45, 5.9, -5.0): "aluminium",
        (0.6, 0.0, -10.5): "air",
        (-7.0, 6.0, -11.5): "air",  # 4 x 1 mm hole in the cuboid
        (-7.0 + 1.9, 6.0, -11.5): "air",
        (-7.0 + 2.5, 6.0, -11.5): "pmma",  # its 1 mm wall
        (-7.0, 6.0 + 1.0, -11.5): "pmma",
        (-7.0, -6.0, -9.0): "air",  # 2 mm hole
        (-7.0, -6.0 + 2.0, -9.0): "pmma",
        (-7.0, -6.0 + 2.0, -2.0): "pmma",  # above the rim
        (7.0, 0.0, -14.0): "air",  # 0.8 mm hole
        (7.0 + 1.0, 0.0, -14.0): "pmma",
        (7.0, 0.0, -11.0): "air",  # above the small cylinder
    }
    assert _material_at(s, list(probes)) == list(probes.values())
    vg = VolumeGeometry.cube(811, 100.0)
    pmma = s.material_mask(vg, "pmma").sum() * vg.voxel_volume_mm3
    box = 30 * 30 * 14 - 27 * 27 * 12.5
    objects = (6 * 3 * 10 - 4 * 1 * 10) + np.pi * (3**2 - 1**2) * 15 + np.pi * (1.5**2 - 0.4**2) * 5
    assert pmma == pytest.approx(box + objects, rel=0.03)  # thin walls: a few % voxelisation error
    assert s.bounding_radius_mm <= MAX_RADIUS_MM
