"""Exact ray chords through the holder's primitives, against dense sampling of ``contains``."""

import numpy as np
import pytest

from ctgym.geometry import rotation_from_direction
from ctgym.samples import Box, Cylinder, Sphere, get_sample, standard_holder
from ctgym.samples.chords import detector_chords, holder_body, ray_chords, supports


def sampled_chord(shape, origin, dirs, t_max=600.0, n=60_001):
    """Chord length by counting samples inside ``shape`` along each ray (step 10 um)."""
    t = np.linspace(0.0, t_max, n)
    out = []
    for d in dirs:
        pts = origin + t[:, None] * d
        out.append(shape.contains(pts).sum() * (t[1] - t[0]))
    return np.array(out)


def rays_towards(rng, shape_centre, n=24, spread=25.0):
    origin = np.array([-300.0, 3.0, -2.0])
    targets = np.asarray(shape_centre) + rng.uniform(-spread, spread, size=(n, 3))
    dirs = targets - origin
    return origin, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "shape",
    [
        Sphere((5.0, -3.0, 2.0), 7.5),
        Cylinder((0.0, 0.0, -26.0), 30.0, 16.0),  # the holder's disc
        Cylinder((2.0, 1.0, 4.0), 6.0, 30.0, axis=(1.0, 0.5, -0.3)),  # oblique
        Box((1.0, 2.0, -3.0), (22.0, 18.0, 30.0)),
        Box((0.0, 4.0, 1.0), (4.0, 30.0, 50.0), rotation=rotation_from_direction((0.3, 1.0, 0.2), 0.4).T),
    ],
)
def test_chords_match_dense_sampling(shape):
    rng = np.random.default_rng(0)
    lo, hi = shape.bounds()
    origin, dirs = rays_towards(rng, shape.centre_mm, n=40, spread=0.45 * float(np.max(hi - lo)))
    exact = ray_chords(shape, origin, dirs)
    assert exact.shape == (len(dirs),)
    np.testing.assert_allclose(exact, sampled_chord(shape, origin, dirs), atol=0.02)
    assert np.any(exact > 1.0) and np.any(exact == 0.0)  # the rays hit and miss


def test_chords_keep_leading_axes():
    shape = Cylinder((0.0, 0.0, 0.0), 10.0, 10.0)
    origin = np.array([-300.0, 0.0, 0.0])
    dirs = np.tile([1.0, 0.0, 0.0], (2, 3, 1))
    np.testing.assert_allclose(ray_chords(shape, origin, dirs), np.full((2, 3), 20.0))


def test_ray_along_the_cylinder_axis():
    shape = Cylinder((0.0, 0.0, 0.0), 10.0, 16.0, axis=(1.0, 0.0, 0.0))
    origin = np.array([-300.0, 0.0, 0.0])
    np.testing.assert_allclose(ray_chords(shape, origin, np.array([[1.0, 0.0, 0.0]])), [16.0])
    off = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(ray_chords(shape, origin + np.array([0, 20.0, 0]), off), [0.0])


def test_holder_body_leaves_out_the_spheres():
    body = holder_body(get_sample("paper-1"))
    assert [m for m, _ in body] == ["pom"]
    shapes = body[0][1]
    assert len(shapes) == 2 and all(type(s).__name__ == "Cylinder" for s in shapes)
    assert holder_body(standard_holder()) == body
    assert holder_body(object()) == ()
    assert supports(Sphere((0, 0, 0), 1.0)) and not supports(object())


GRID_SHAPES = [
    Sphere((5.0, -3.0, 2.0), 7.5),
    Cylinder((0.0, 0.0, -26.0), 30.0, 16.0),  # the holder's disc
    Cylinder((2.0, 1.0, 4.0), 6.0, 30.0, axis=(1.0, 0.5, -0.3)),  # oblique
    Box((1.0, 2.0, -3.0), (22.0, 18.0, 30.0)),
    Box((0.0, 4.0, 1.0), (4.0, 30.0, 50.0), rotation=rotation_from_direction((0.3, 1.0, 0.2), 0.4).T),
]
SRC = np.array([-300.0, 3.0, -2.0])
DET = np.array([900.0, 0.0, 0.0])
U = np.array([0.0, 1.6875, 0.1])  # per column
V = np.array([0.05, 0.0, -1.6875])  # per row


def unit_rays(rows, cols):
    """The ``(..., 3)`` unit rays from SRC through DET + cols U + rows V."""
    e = DET + np.asarray(cols)[..., None] * U + np.asarray(rows)[..., None] * V - SRC
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


@pytest.mark.parametrize("shape", GRID_SHAPES)
def test_detector_chords_equal_ray_chords(shape):
    """The separable chords of a detector grid are ray_chords of the same rays, hits and misses."""
    rows = np.arange(-60.0, 60.0, 0.7)[:, None]
    cols = np.arange(-60.0, 60.0, 0.9)[None, :]
    fast = detector_chords([shape], SRC, DET, U, V, rows, cols)
    slow = ray_chords(shape, SRC, unit_rays(*np.broadcast_arrays(rows, cols)))
    assert fast.shape == slow.shape == (len(rows), cols.shape[1])
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-8)
    assert np.any(slow > 1.0) and np.any(slow == 0.0)


def test_detector_chords_sum_shapes_in_any_layout():
    """Several shapes are summed; the grid may be laid out either way round; no shape gives 0."""
    rng = np.random.default_rng(3)
    pr, pc = rng.uniform(-50, 50, 40), rng.uniform(-50, 50, 40)
    o = np.array([-0.25, 0.25])
    last = detector_chords(GRID_SHAPES, SRC, DET, U, V, pr + o[:, None, None], pc + o[None, :, None])  # (2, 2, P)
    first = detector_chords(
        GRID_SHAPES, SRC, DET, U, V, pr[:, None, None] + o[:, None], pc[:, None, None] + o
    )  # (P, 2, 2)
    np.testing.assert_allclose(last.transpose(2, 0, 1), first, rtol=0, atol=1e-9)
    singles = sum(
        detector_chords([s], SRC, DET, U, V, pr + o[:, None, None], pc + o[None, :, None]) for s in GRID_SHAPES
    )
    np.testing.assert_allclose(last, singles, rtol=0, atol=1e-9)
    assert np.any(last > 0)
    np.testing.assert_array_equal(detector_chords([], SRC, DET, U, V, pr[:, None], pc[None, :]), np.zeros((40, 40)))
    with pytest.raises(TypeError, match="Sphere, Cylinder and Box"):
        detector_chords([object()], SRC, DET, U, V, pr, pc)


def test_detector_chords_along_and_across_an_axis():
    """Rays exactly along a cylinder's axis cross its length; rays exactly across it (parallel to
    its end faces) cross its diameter inside the faces' slab and nothing outside it."""
    disc = Cylinder((0.0, 0.0, 0.0), 10.0, 16.0)
    u, v = np.array([1.6875, 0.0, 0.0]), np.array([0.0, 1.6875, 0.0])
    along = detector_chords(
        [disc], (0.0, 0.0, -300.0), (0.0, 0.0, 900.0), u, v, np.array([0.0, 0.0]), np.array([0.0, 23.5])
    )
    np.testing.assert_allclose(along[0], 16.0, atol=1e-12)  # the axis itself
    e = np.array([[0.0, 0.0, 1200.0], [23.5 * 1.6875, 0.0, 1200.0]])
    np.testing.assert_allclose(
        along, ray_chords(disc, np.array([0.0, 0.0, -300.0]), e / np.linalg.norm(e, axis=1, keepdims=True)), atol=1e-9
    )
    assert 0.0 < along[1] < 15.0  # in through an end face, out through the side wall
    u, v = np.array([0.0, 1.6875, 0.0]), np.array([0.0, 0.0, 1.6875])
    for z, expect in ((0.0, 20.0), (5.0, 20.0), (12.0, 0.0)):
        across = detector_chords([disc], (-300.0, 0.0, z), (900.0, 0.0, z), u, v, np.zeros(1), np.zeros(1))
        np.testing.assert_allclose(across, [expect], atol=1e-12)
        np.testing.assert_allclose(
            across, ray_chords(disc, np.array([-300.0, 0.0, z]), np.array([[1.0, 0.0, 0.0]])), atol=1e-12
        )
    box = Box((0.0, 0.0, 0.0), (10.0, 12.0, 14.0))
    face_on = detector_chords(
        [box], (-300.0, 0.0, 0.0), (900.0, 0.0, 0.0), u, v, np.array([0.0, 3.0]), np.array([0.0, 0.0])
    )
    np.testing.assert_allclose(face_on[0], 10.0, atol=1e-12)
    assert np.isfinite(face_on).all() and face_on[1] > 10.0  # an oblique ray through the same faces


def test_only_analytic_shapes_have_exact_chords():
    """Box, Cylinder and Sphere carry their chords; the array-backed shapes say they have none."""
    from ctgym.samples import VoxelShape

    vox = VoxelShape(np.ones((2, 2, 2), dtype=np.uint8), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 1)
    assert not vox.has_exact_chords and not supports(vox)
    with pytest.raises(TypeError, match="VoxelShape"):
        vox.chords(np.zeros(3), np.array([[1.0, 0.0, 0.0]]))
    with pytest.raises(TypeError, match="VoxelShape"):
        ray_chords(vox, np.zeros(3), np.array([[1.0, 0.0, 0.0]]))
    ball = Sphere((0.0, 0.0, 0.0), 2.0)
    ray = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(ray_chords(ball, (-10.0, 0.0, 0.0), ray), ball.chords((-10.0, 0.0, 0.0), ray))
    np.testing.assert_allclose(ball.chords((-10.0, 0.0, 0.0), ray), [4.0])
