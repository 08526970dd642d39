"""The Sample type: override order, roles and masks, caching, immutability, validation."""

import pickle

import numpy as np
import pytest

from ctgym.errors import SampleError
from ctgym.geometry import VolumeGeometry
from ctgym.samples import Box, Cylinder, Part, Sample, get_sample, list_samples
from ctgym.samples.holder import HOLDER_TOP_Z_MM

VG = VolumeGeometry.cube(64, 100.0)


def _block(material="pmma", hole=True):
    parts = [Part(Box((0.0, 0.0, 0.0), (20.0, 20.0, 20.0)), material)]
    if hole:
        parts.append(Part(Cylinder((0.0, 0.0, 0.0), 4.0, 20.0), "air"))
    parts.append(Part(Box((0.0, 0.0, 5.0), (4.0, 4.0, 4.0)), "steel"))  # inside the hole: overrides it
    return Sample("block", parts, absorber_materials=("steel",))


def test_later_parts_override_and_roles_partition():
    s = _block()
    assert s.materials[0] == "air"
    lab = s.labels(VG)
    assert lab.dtype == np.uint8 and lab.shape == VG.shape
    xs, _ys, zs = (VG.axis_mm(a) for a in "xyz")
    i0 = np.argmin(np.abs(xs))
    k_steel = np.argmin(np.abs(zs - 5.0))
    k_hole = np.argmin(np.abs(zs + 5.0))
    assert s.materials[lab[k_steel, i0, i0]] == "steel"
    assert s.materials[lab[k_hole, i0, i0]] == "air"  # the hole cut the block
    assert s.materials[lab[k_hole, i0, i0 + 4]] == "pmma"
    h, m, a = s.holder_mask(VG), s.sample_mask(VG), s.absorber_mask(VG)
    assert not (h & m).any()
    assert np.array_equal(a, m & (lab == s.label_of("steel")))
    assert np.array_equal(lab != 0, h | m)  # every non-air voxel is holder or sample
    # holder voxels carry holder materials only
    assert set(np.unique(lab[h])) <= {s.label_of("pom"), s.label_of("aluminium")}


def test_labels_at_points_match_the_grid():
    s = get_sample("paper-1")
    vg = VolumeGeometry((40, 36, 44), (2.5, 2.7, 2.3))
    pts = vg.centres_mm().reshape(-1, 3)
    np.testing.assert_array_equal(s.labels_at(pts).reshape(vg.shape), s.labels(vg))


def test_holder_spheres_are_never_absorbers():
    s = Sample("al", [Part(Box((0.0, 0.0, 0.0), (10.0, 10.0, 10.0)), "aluminium")], absorber_materials=("aluminium",))
    vg = VolumeGeometry.cube(96, 100.0)
    al = s.material_mask(vg, "aluminium")
    assert (al & s.holder_mask(vg)).any()  # the spheres are aluminium
    assert not (s.absorber_mask(vg) & s.holder_mask(vg)).any()
    assert s.absorber_mask(vg).sum() * vg.voxel_volume_mm3 == pytest.approx(1000.0, rel=0.15)


def test_grids_are_cached_read_only_and_shared():
    s = _block()
    a = s.labels(VG)
    assert s.labels(VG) is a
    assert not a.flags.writeable
    with pytest.raises(ValueError):
        a[0, 0, 0] = 1
    assert s.labels(VolumeGeometry.cube(32, 100.0)).shape == (32, 32, 32)


def test_frozen_hashable_pickles_and_repr():
    s = get_sample("paper-1")
    with pytest.raises(AttributeError):
        s.name = "x"
    t = pickle.loads(pickle.dumps(s))
    assert t == s and hash(t) == hash(s) and t.key == s.key
    assert np.array_equal(t.labels(VG), s.labels(VG))
    assert "paper-1" in repr(s) and "aluminium" in repr(s)
    assert get_sample("paper-1") != get_sample("paper-2")


def test_anisotropic_grid_voxel_centres():
    s = Sample("cube", [Part(Box((0.0, 0.0, 10.0), (10.0, 10.0, 10.0)), "pmma")])
    vg = VolumeGeometry((50, 25, 20), (2.0, 4.0, 5.0))  # (dz, dy, dx)
    m = s.sample_mask(vg)
    z, y, x = np.meshgrid(vg.axis_mm("z"), vg.axis_mm("y"), vg.axis_mm("x"), indexing="ij")
    ref = (np.abs(x) <= 5) & (np.abs(y) <= 5) & (np.abs(z - 10) <= 5)
    np.testing.assert_array_equal(m, ref)


def test_validation_errors_name_the_problem():
    box = Part(Box((0.0, 0.0, 0.0), (10.0, 10.0, 10.0)), "pmma")
    with pytest.raises(SampleError, match=r"unknown material 'unobtainium'.*pmma"):
        Part(Box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)), "unobtainium")
    with pytest.raises(SampleError, match="absorber material 'steel' is not a material of its parts"):
        Sample("x", [box], absorber_materials=("steel",))
    with pytest.raises(SampleError, match=r"does not fit.*50.0 mm"):
        Sample("x", [Part(Box((0.0, 0.0, 45.0), (10.0, 10.0, 10.0)), "pmma")])
    with pytest.raises(SampleError, match="role 'sample'"):
        Sample("x", [Part(box.shape, "pmma", "holder")])
    with pytest.raises(SampleError, match="no parts"):
        Sample("x", [])
    with pytest.raises(SampleError, match="not in sample"):
        _block().label_of("titanium")


def test_get_sample_names():
    assert {"paper-1", "paper-2"} <= set(list_samples())
    with pytest.raises(SampleError, match=r"unknown sample 'paper-3'.*paper-1"):
        get_sample("paper-3")
    s = get_sample("paper-2")
    assert get_sample(s) is s
    assert s.holder.top_z_mm == HOLDER_TOP_Z_MM
