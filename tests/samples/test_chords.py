"""Exact ray chords through the holder's primitives, against dense sampling of ``contains``."""

import numpy as np
import pytest

from ctgym.samples.chords import holder_body, ray_chords, supports
from ctgym.geometry import rotation_from_direction
from ctgym.samples import Box, Cylinder, Sphere, get_sample, standard_holder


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
    np.testing.assert_allclose(ray_chords(shape, origin + [0, 20.0, 0], off), [0.0])


def test_holder_body_leaves_out_the_spheres():
    body = holder_body(get_sample("paper-1"))
    assert [m for m, _ in body] == ["pom"]
    shapes = body[0][1]
    assert len(shapes) == 2 and all(type(s).__name__ == "Cylinder" for s in shapes)
    assert holder_body(standard_holder()) == body
    assert holder_body(object()) == ()
    assert supports(Sphere((0, 0, 0), 1.0)) and not supports(object())
