"""Primitives: mask == contains, bounds and radii are tight, voxel counts converge to volumes."""

import numpy as np
import pytest
import trimesh

from ctgym.errors import SampleError
from ctgym.samples.shapes import Box, Cylinder, MeshShape, Sphere, VoxelShape, random_rotation

AXES = np.linspace(-20, 20, 41)


def _grid_points(xs, ys, zs):
    z, y, x = np.meshgrid(zs, ys, xs, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def _shapes(rng):
    rot = random_rotation(rng)
    return [
        Box((1.0, -2.0, 3.0), (12.0, 7.0, 20.0)),
        Box((1.0, -2.0, 3.0), (12.0, 7.0, 20.0), rot),
        Cylinder((0.5, 1.5, -2.0), 6.0, 18.0),
        Cylinder((0.5, 1.5, -2.0), 6.0, 18.0, rot[:, 0]),
        Sphere((2.0, -3.0, 1.0), 9.0),
    ]


def test_mask_equals_contains_and_bounds_hold():
    rng = np.random.default_rng(0)
    xs, ys, zs = AXES + 0.13, AXES - 0.21, AXES + 0.07
    pts = _grid_points(xs, ys, zs)
    for shape in _shapes(rng):
        m = shape.mask(xs, ys, zs)
        assert m.shape == (zs.size, ys.size, xs.size)
        np.testing.assert_array_equal(m.ravel(), shape.contains(pts))
        inside = pts[m.ravel()]
        lo, hi = shape.bounds()
        assert np.all(inside >= lo - 1e-9) and np.all(inside <= hi + 1e-9)
        if getattr(shape, "rotation", None) is None and getattr(shape, "axis", (0, 0, 1)) == (0.0, 0.0, 1.0):
            # an axis-aligned box is tight: inside points come within one grid step of every face
            assert np.all(inside.min(axis=0) - lo < 1.01) and np.all(hi - inside.max(axis=0) < 1.01)
        assert np.linalg.norm(inside, axis=1).max() <= shape.max_radius_mm + 1e-9


def test_voxel_counts_converge_to_volumes():
    rng = np.random.default_rng(1)
    h = 0.2
    ax = np.arange(-24, 24, h) + h / 2
    for shape in _shapes(rng):
        count = shape.mask(ax, ax, ax).sum() * h**3
        assert count == pytest.approx(shape.volume_mm3, rel=0.02)


def test_max_radius_is_attained():
    rng = np.random.default_rng(2)
    rot = random_rotation(rng)
    cyl = Cylinder((3.0, -4.0, 10.0), 5.0, 8.0, rot[:, 2])
    # dense samples of the two rims reach the analytic radius
    a = np.array(cyl.axis)
    e1 = np.cross(a, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    t = np.linspace(0, 2 * np.pi, 20001)
    rims = [
        np.array(cyl.centre_mm) + s * 4.0 * a + 5.0 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
        for s in (-1, 1)
    ]
    best = max(np.linalg.norm(r, axis=1).max() for r in rims)
    assert cyl.max_radius_mm == pytest.approx(best, abs=1e-6)
    # and the rims touch the bounding box on every side
    rim = np.concatenate(rims)
    lo, hi = cyl.bounds()
    np.testing.assert_allclose(rim.min(axis=0), lo, atol=1e-6)
    np.testing.assert_allclose(rim.max(axis=0), hi, atol=1e-6)
    box = Box((1, 2, 3), (2, 4, 6), rot)
    assert box.max_radius_mm == pytest.approx(np.linalg.norm(box._corners(), axis=1).max())


def test_random_rotation_is_proper_and_seeded():
    r1 = random_rotation(np.random.default_rng(5))
    r2 = random_rotation(np.random.default_rng(5))
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_allclose(r1 @ r1.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r1) == pytest.approx(1.0)


def test_voxel_shape_round_trip_and_bounds():
    rng = np.random.default_rng(3)
    lab = rng.integers(0, 3, size=(6, 5, 4)).astype(np.uint8)
    lab[0] = 0  # an empty bottom layer: the tight bounds start one voxel up
    vs = (1.0, 2.0, 0.5)  # (dz, dy, dx)
    shape = VoxelShape(lab, vs, (1.0, -1.0, 2.0), 2)
    xs = 1.0 + (np.arange(4) - 1.5) * 0.5
    ys = -1.0 + (np.arange(5) - 2.0) * 2.0
    zs = 2.0 + (np.arange(6) - 2.5) * 1.0
    np.testing.assert_array_equal(shape.mask(xs, ys, zs), lab == 2)
    np.testing.assert_array_equal(shape.contains(_grid_points(xs, ys, zs)), (lab == 2).ravel())
    assert shape.volume_mm3 == pytest.approx((lab == 2).sum() * 1.0)
    lo, _hi = shape.bounds()
    assert lo[2] >= 2.0 - 3.0 + 1.0 - 1e-12  # first layer empty
    # points outside the grid are outside
    assert not shape.contains(np.array([[100.0, 0, 0], [1.0, -1.0, -50.0]])).any()
    with pytest.raises(SampleError, match="does not occur"):
        VoxelShape(lab, vs, (0, 0, 0), 7)


def test_mesh_shape_matches_trimesh_solids():
    box = trimesh.creation.box(extents=(10.0, 6.0, 8.0))
    box.apply_translation((1.0, 2.0, -1.0))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=7.0)
    h = 0.5
    ax = np.arange(-12, 12, h) + 0.137
    ref_box = Box((1.0, 2.0, -1.0), (10.0, 6.0, 8.0))
    m = MeshShape(box.vertices, box.faces)
    np.testing.assert_array_equal(m.mask(ax, ax, ax), ref_box.mask(ax, ax, ax))
    assert m.volume_mm3 == pytest.approx(480.0)
    s = MeshShape(ball.vertices, ball.faces)
    count = s.mask(ax, ax, ax).sum() * h**3
    assert count == pytest.approx(ball.volume, rel=0.03)
    pts = np.random.default_rng(4).uniform(-9, 9, size=(3000, 3))
    r = np.linalg.norm(pts, axis=1)
    inside = s.contains(pts)
    assert inside[r < 6.8].all() and not inside[r > 7.01].any()


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Box((0, 0, 0), (1, -1, 1)), "positive"),
        (lambda: Box((0, 0), (1, 1, 1)), "triple"),
        (lambda: Box((0, 0, 0), (1, 1, 1), np.diag([1.0, 1.0, -1.0])), "determinant"),
        (lambda: Cylinder((0, 0, 0), 1.0, 2.0, (0, 0, 0)), "non-zero"),
        (lambda: Sphere((0, 0, np.nan), 1.0), "finite"),
        (lambda: MeshShape(np.zeros((3, 2)), [[0, 1, 2]]), r"\(n, 3\)"),
    ],
)
def test_malformed_shapes_raise(make, match):
    with pytest.raises(SampleError, match=match):
        make()
