"""Import: round trips for every format, placement on the holder, and every malformed input."""

import json

import numpy as np
import pytest
import tifffile
import trimesh

from ctgym.errors import SampleError
from ctgym.geometry import VolumeGeometry
from ctgym.samples import HOLDER_TOP_Z_MM, MAX_RADIUS_MM, get_sample, load_sample, sample_from_labels

MATS = ["air", "pmma", "steel"]


def _volume():
    lab = np.zeros((12, 10, 14), dtype=np.uint8)  # (z, y, x), 1 mm voxels
    lab[:, 2:8, 1:13] = 1
    lab[3:6, 4:6, 5:9] = 2
    lab[8:, 3:5, 3:5] = 0  # a hole
    return lab


def _embedded(sample, lab, grid):
    """The sample's labels on ``grid`` where the imported volume sits (it is centred, on the holder)."""
    nz, ny, nx = lab.shape
    zs, ys, xs = grid.axis_mm("z"), grid.axis_mm("y"), grid.axis_mm("x")
    k0 = int(np.argmin(np.abs(zs - (HOLDER_TOP_Z_MM + 0.5))))
    j0 = int(np.argmin(np.abs(ys + (ny - 1) / 2)))
    i0 = int(np.argmin(np.abs(xs + (nx - 1) / 2)))
    return sample.labels(grid)[k0 : k0 + nz, j0 : j0 + ny, i0 : i0 + nx]


def _global(sample, lab):
    lut = np.array([sample.materials.index(m) for m in MATS], dtype=np.uint8)
    return lut[lab]


def test_npz_round_trip(tmp_path):
    lab = _volume()
    path = tmp_path / "part.npz"
    np.savez(path, labels=lab, voxel_size=1.0, materials=np.array(MATS))
    s = get_sample(path)
    assert s.name == "part" and s.absorber_materials == ("steel",)  # steel >= aluminium by default
    grid = VolumeGeometry((100, 100, 100), 1.0)  # voxel centres on the imported ones
    np.testing.assert_array_equal(_embedded(s, lab, grid), _global(s, lab))
    # resting on the holder, centred on its axis
    m = s.sample_mask(grid)
    zs = grid.axis_mm("z")[m.any(axis=(1, 2))]
    assert zs.min() == pytest.approx(HOLDER_TOP_Z_MM + 0.5)
    assert s.absorber_volume_mm3() == pytest.approx((lab == 2).sum())
    assert s.absorber_mask(grid).sum() == (lab == 2).sum()


def test_npz_anisotropic_and_cropped(tmp_path):
    lab = np.zeros((8, 9, 10), dtype=np.int32)
    lab[2:5, 3:7, 1:9] = 1  # air padding around: cropped before placement
    path = tmp_path / "aniso.npz"
    np.savez(
        path,
        labels=lab,
        voxel_size=np.array([2.0, 1.0, 0.5]),
        materials=np.array(["air", "pom"]),
        absorber_materials=np.array([], dtype="<U1"),
    )
    s = load_sample(path)
    assert s.absorber_materials == ()
    grid = VolumeGeometry((200, 200, 200), 0.25)
    m = s.sample_mask(grid)
    for axis, size in ((0, 6.0), (1, 4.0), (2, 4.0)):
        other = tuple(a for a in range(3) if a != axis)
        occ = np.nonzero(m.any(axis=other))[0]
        assert (occ[-1] - occ[0] + 1) * 0.25 == pytest.approx(size)


def test_tif_and_npy_with_sidecar(tmp_path):
    lab = _volume()
    tifffile.imwrite(tmp_path / "stack.tif", lab)
    np.save(tmp_path / "arr.npy", lab)
    side = {"voxel_size": [1.0, 1.0, 1.0], "materials": MATS, "absorber_materials": ["steel"]}
    for stem in ("stack", "arr"):
        (tmp_path / f"{stem}.json").write_text(json.dumps(side))
    grid = VolumeGeometry((100, 100, 100), 1.0)
    for f in ("stack.tif", "arr.npy"):
        s = load_sample(tmp_path / f)
        np.testing.assert_array_equal(_embedded(s, lab, grid), _global(s, lab))


def test_stl_mesh(tmp_path):
    mesh = trimesh.creation.cylinder(radius=8.0, height=20.0, sections=64)
    mesh.apply_translation((100.0, 50.0, 7.0))  # anywhere: it is re-centred on the holder
    path = tmp_path / "rod.stl"
    mesh.export(path)
    s = load_sample(path)
    assert s.materials[-1] == "pmma" and s.absorber_materials == ()
    grid = VolumeGeometry.cube(200, 100.0)
    m = s.sample_mask(grid)
    assert m.sum() * grid.voxel_volume_mm3 == pytest.approx(mesh.volume, rel=0.03)
    zs = grid.axis_mm("z")[m.any(axis=(1, 2))]
    assert zs.min() == pytest.approx(HOLDER_TOP_Z_MM + 0.25, abs=0.26)
    (tmp_path / "rod.json").write_text(json.dumps({"material": "titanium"}))
    assert load_sample(path).materials[-1] == "titanium"
    assert load_sample(path, material="aluminium").absorber_materials == ("aluminium",)


def _bad(tmp_path, name, **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "arrays, match",
    [
        ({"labels": np.ones((4, 4), np.uint8), "voxel_size": 1.0, "materials": np.array(MATS)}, "3-D"),
        ({"labels": np.ones((4, 4, 4), np.float32), "voxel_size": 1.0, "materials": np.array(MATS)}, "integers"),
        ({"labels": np.ones((4, 4, 4), np.uint8), "materials": np.array(MATS)}, "missing voxel_size"),
        (
            {"labels": np.ones((4, 4, 4), np.uint8), "voxel_size": [1.0, 2.0], "materials": np.array(MATS)},
            r"\(dz, dy, dx\)",
        ),
        ({"labels": np.ones((4, 4, 4), np.uint8), "voxel_size": -1.0, "materials": np.array(MATS)}, "positive"),
        (
            {"labels": np.ones((4, 4, 4), np.uint8), "voxel_size": 1.0, "materials": np.array(["air", "cheese"])},
            "unknown material 'cheese'.*pmma",
        ),
        (
            {"labels": np.full((4, 4, 4), 5, np.uint8), "voxel_size": 1.0, "materials": np.array(MATS)},
            "label 5 has no material.*0=air",
        ),
        (
            {"labels": np.ones((4, 4, 4), np.uint8), "voxel_size": 1.0, "materials": np.array(["pmma", "air"])},
            r"materials\[0\] must be 'air'",
        ),
        ({"labels": np.zeros((4, 4, 4), np.uint8), "voxel_size": 1.0, "materials": np.array(MATS)}, "only air"),
        ({"voxel_size": 1.0, "materials": np.array(MATS)}, "missing array 'labels'"),
        ({"labels": np.ones((4, 4, 4), np.uint8), "voxel_size": 1.0}, "missing materials"),
        (
            {"labels": np.ones((10, 10, 10), np.uint8), "voxel_size": 9.0, "materials": np.array(MATS)},
            r"does not fit.*at most 50.0 mm.*never scaled",
        ),
    ],
)
def test_malformed_volumes(tmp_path, arrays, match):
    path = _bad(tmp_path, "bad.npz", **arrays)
    with pytest.raises(SampleError, match=match):
        load_sample(path)


def test_malformed_files(tmp_path):
    lab = _volume()
    tifffile.imwrite(tmp_path / "nojson.tif", lab)
    with pytest.raises(SampleError, match=r"sidecar nojson.json with voxel_size"):
        load_sample(tmp_path / "nojson.tif")
    np.save(tmp_path / "a.npy", lab)
    (tmp_path / "a.json").write_text(json.dumps({"voxel_size": 1, "materials": MATS, "colour": "red"}))
    with pytest.raises(SampleError, match=r"unknown keys.*colour.*allowed"):
        load_sample(tmp_path / "a.npy")
    (tmp_path / "a.json").write_text("{not json")
    with pytest.raises(SampleError, match="not valid JSON"):
        load_sample(tmp_path / "a.npy")
    open_box = trimesh.creation.box(extents=(5, 5, 5))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)  # drop a face: no longer closed
    open_box.export(tmp_path / "open.stl")
    with pytest.raises(SampleError, match="not watertight"):
        load_sample(tmp_path / "open.stl")
    big = trimesh.creation.box(extents=(80, 80, 80))
    big.export(tmp_path / "big.stl")
    with pytest.raises(SampleError, match="does not fit"):
        load_sample(tmp_path / "big.stl")
    with pytest.raises(SampleError, match="unknown material"):
        load_sample(tmp_path / "big.stl", material="cheese")
    (tmp_path / "x.obj").write_text("")
    with pytest.raises(SampleError, match=r"unsupported file type '.obj'.*npz"):
        load_sample(tmp_path / "x.obj")
    with pytest.raises(SampleError, match="no such file"):
        load_sample(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(SampleError, match="cannot read"):
        load_sample(tmp_path / "junk.npz")
    with pytest.raises(SampleError, match="absorber material 'steel' is not in the sample"):
        sample_from_labels(lab == 1, 1.0, ["air", "pmma"], absorber_materials=["steel"])


def test_largest_fitting_volume_is_accepted():
    # a 40 mm cube above the holder reaches sqrt(20^2 + 20^2 + 22^2) = 35.9 mm: fits
    s = sample_from_labels(np.ones((40, 40, 40), np.uint8), 1.0, ["air", "pmma"])
    assert s.bounding_radius_mm <= MAX_RADIUS_MM
