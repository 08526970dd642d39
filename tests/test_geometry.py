"""Volume and cone-beam geometry, the scanner set-up and pose <-> geometry (ctgym/geometry.py)."""

from __future__ import annotations

import numpy as np
import pytest

from ctgym.errors import GeometryError
from ctgym.geometry import (
    BEAM_AXIS,
    ConeBeamGeometry,
    ScannerSetup,
    VolumeGeometry,
    direction_from_rotation,
    rotation_angle_deg,
    rotation_from_direction,
    rotation_matrix,
)

NAMESPACE = {"VolumeGeometry": VolumeGeometry, "ConeBeamGeometry": ConeBeamGeometry}


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


@pytest.fixture
def scanner():
    return ScannerSetup(sod_mm=300.0, sdd_mm=1200.0, det_rows=256, det_cols=192, pixel_mm=1.6875, binning=4)


@pytest.fixture
def geom(scanner):
    rng = np.random.default_rng(0)
    return scanner.geometry(_random_rotations(rng, 7), rng.normal(scale=5.0, size=(7, 3)))


# ---------------------------------------------------------------- VolumeGeometry


@pytest.mark.parametrize(
    "vg",
    [
        VolumeGeometry((32, 32, 32), 3.125),
        VolumeGeometry((5, 7, 9), (0.1, 1.0 / 3.0, 2.5e-3)),
        VolumeGeometry.cube(48, 100.0),
    ],
)
def test_volume_geometry_repr_round_trips(vg):
    back = eval(repr(vg), NAMESPACE)
    assert back == vg and back.shape == vg.shape and back.voxel_size == vg.voxel_size


def test_volume_geometry_axes_are_centred_and_refine_keeps_the_extent():
    vg = VolumeGeometry((4, 6, 8), (2.0, 1.5, 0.5))
    assert vg.extent_mm == (8.0, 9.0, 4.0)
    np.testing.assert_allclose(vg.axis_mm("x"), [-1.75, -1.25, -0.75, -0.25, 0.25, 0.75, 1.25, 1.75])
    for axis in "xyz":
        assert vg.axis_mm(axis).sum() == pytest.approx(0.0, abs=1e-12)
    c = vg.centres_mm()
    assert c.shape == (4, 6, 8, 3)
    assert tuple(c[1, 2, 3]) == (vg.axis_mm("x")[3], vg.axis_mm("y")[2], vg.axis_mm("z")[1])
    fine = vg.refined(3)
    assert fine.shape == (12, 18, 24) and fine.extent_mm == pytest.approx(vg.extent_mm)
    assert vg.n_voxels == 192 and vg.voxel_volume_mm3 == pytest.approx(1.5)


@pytest.mark.parametrize(
    "shape, voxel",
    [
        ((32, 32), 1.0),
        ((0, 4, 4), 1.0),
        ((4, 4, 4.5), 1.0),
        ((4, 4, 4), 0.0),
        ((4, 4, 4), (1.0, 1.0)),
        ((4, 4, 4), float("nan")),
        ((4, 4, 4), (1.0, -1.0, 1.0)),
    ],
)
def test_volume_geometry_rejects_bad_input(shape, voxel):
    with pytest.raises(GeometryError):
        VolumeGeometry(shape, voxel)


def test_volume_geometry_rejects_bad_refinement():
    with pytest.raises(GeometryError, match="factor"):
        VolumeGeometry((4, 4, 4), 1.0).refined(1.5)


# ---------------------------------------------------------------- ConeBeamGeometry


def test_cone_beam_repr_round_trips_bit_for_bit(geom):
    back = eval(repr(geom), NAMESPACE)
    assert back == geom
    for name in ("src", "det", "u", "v"):
        assert np.array_equal(getattr(back, name), getattr(geom, name))


def test_cone_beam_repr_round_trips_awkward_values():
    """Values across many decades, negative zero and small components survive repr -> eval."""
    vals = np.array([[1.2345678901234567e-3, -3.0e-12, 2.0 / 3.0], [-0.0, 1e8 / 7.0, 5.5e-5]])
    g = ConeBeamGeometry(vals, vals + 1.0, np.array([[0.1, 0.0, 0.0]] * 2), np.array([[0.0, 0.1, 1e-20]] * 2), (3, 4))
    assert eval(repr(g), NAMESPACE) == g
    # Values of one magnitude, printed in fixed notation, need all their significant digits.
    small = np.array([[0.0012345678901234567, 0.5, 0.25], [0.3, 0.2, 0.1]])
    g = ConeBeamGeometry(small, small + 1.0, small + 2.0, small + 3.0, (3, 4))
    assert eval(repr(g), NAMESPACE) == g
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-3, 3)
        g = ConeBeamGeometry(a, a + 1.0, a + 2.0, a + 3.0, (3, 4))
        assert eval(repr(g), NAMESPACE) == g


def test_astra_vectors_round_trip(geom):
    vec = geom.to_astra_vec()
    assert vec.shape == (geom.n_views, 12)
    np.testing.assert_array_equal(vec[:, 0:3], geom.src)
    np.testing.assert_array_equal(vec[:, 9:12], geom.v)
    assert ConeBeamGeometry.from_astra_vec(vec, geom.det_shape) == geom
    with pytest.raises(GeometryError, match="12"):
        ConeBeamGeometry.from_astra_vec(vec[:, :11], geom.det_shape)


def test_indexing_and_concatenation(geom):
    assert len(geom) == geom.n_views == 7
    one = geom[3]
    assert one.n_views == 1 and np.array_equal(one.src[0], geom.src[3])
    assert geom[-1] == geom[6]
    assert geom[1:4].n_views == 3
    mask = np.array([True, False, True, False, False, True, False])
    assert geom[mask] == geom[[0, 2, 5]]
    assert ConeBeamGeometry.concatenate([geom[:2], geom[2:5], geom[5:]]) == geom
    assert ConeBeamGeometry.concatenate([geom[4], geom[1]]) == geom[[4, 1]]
    with pytest.raises(GeometryError, match="empty"):
        ConeBeamGeometry.concatenate([])
    other = ConeBeamGeometry(geom.src[:1], geom.det[:1], geom.u[:1], geom.v[:1], (10, 10))
    with pytest.raises(GeometryError, match="detector shapes"):
        ConeBeamGeometry.concatenate([geom[:1], other])


def test_cone_beam_geometry_is_immutable(geom):
    with pytest.raises(ValueError):
        geom.src[0, 0] = 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"src": np.zeros((2, 3)), "det": np.ones((3, 3))}, "same number of views"),
        ({"u": np.zeros((2, 3))}, "non-zero"),
        ({"src": np.zeros((2, 2))}, r"\(V, 3\)"),
        ({"det": np.full((2, 3), np.inf)}, "non-finite"),
        ({"det_shape": (0, 4)}, "det_shape"),
        ({"det_shape": (4,)}, "det_shape"),
    ],
)
def test_cone_beam_geometry_rejects_bad_input(kwargs, match):
    args = {
        "src": np.zeros((2, 3)),
        "det": np.ones((2, 3)),
        "u": np.eye(3)[[1, 1]],
        "v": np.eye(3)[[2, 2]],
        "det_shape": (4, 5),
    }
    args.update(kwargs)
    with pytest.raises(GeometryError, match=match):
        ConeBeamGeometry(**args)


# ---------------------------------------------------------------- ScannerSetup


def test_scanner_geometry_distances_and_detector_frame(scanner):
    rng = np.random.default_rng(1)
    rots = _random_rotations(rng, 6)
    g0 = scanner.geometry(rots, np.zeros(3))
    # Centred sample: source at sod from the sample origin, detector at sdd from the source.
    np.testing.assert_allclose(np.linalg.norm(g0.src, axis=1), scanner.sod_mm)
    np.testing.assert_allclose(np.linalg.norm(g0.det - g0.src, axis=1), scanner.sdd_mm)
    # The sample origin (the isocentre) lies on the central ray and projects to the detector centre.
    axis = (g0.det - g0.src) / scanner.sdd_mm
    np.testing.assert_allclose(np.cross(-g0.src, axis), 0.0, atol=1e-9)
    # Pixel vectors: binned pitch, orthogonal to each other and to the central ray, u x v against the beam
    # (columns along lab +y, rows along lab -z).
    p = scanner.pixel_mm * scanner.binning
    np.testing.assert_allclose(np.linalg.norm(g0.u, axis=1), p)
    np.testing.assert_allclose(np.linalg.norm(g0.v, axis=1), p)
    np.testing.assert_allclose(np.einsum("vi,vi->v", g0.u, g0.v), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("vi,vi->v", g0.u, axis), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(g0.u, g0.v) / p**2, -axis, atol=1e-12)
    assert g0.det_shape == scanner.det_shape == (64, 48)
    # The beam direction seen from the sample is R^T x.
    np.testing.assert_allclose(axis, np.einsum("vji,j->vi", rots, BEAM_AXIS), atol=1e-12)

    # A translated sample: the source stays at sdd from the detector and at |src_lab - t| from the origin.
    t = rng.normal(scale=10.0, size=(6, 3))
    g = scanner.geometry(rots, t)
    src_lab = np.array([-scanner.sod_mm, 0.0, 0.0])
    np.testing.assert_allclose(np.linalg.norm(g.src, axis=1), np.linalg.norm(src_lab - t, axis=1))
    np.testing.assert_allclose(np.linalg.norm(g.det - g.src, axis=1), scanner.sdd_mm)
    # Mapping back to the lab gives the fixed source and detector.
    np.testing.assert_allclose(np.einsum("vij,vj->vi", rots, g.src) + t, np.tile(src_lab, (6, 1)), atol=1e-9)
    det_lab = np.array([scanner.sdd_mm - scanner.sod_mm, 0.0, 0.0])
    np.testing.assert_allclose(np.einsum("vij,vj->vi", rots, g.det) + t, np.tile(det_lab, (6, 1)), atol=1e-9)


def test_scanner_binning_override(scanner):
    raw = scanner.geometry(np.eye(3), np.zeros(3), binning=1)
    assert raw.det_shape == (256, 192)
    np.testing.assert_allclose(np.linalg.norm(raw.u, axis=1), scanner.pixel_mm)
    two = scanner.geometry(np.eye(3), np.zeros(3), binning=2)
    assert two.det_shape == (128, 96)
    with pytest.raises(GeometryError, match="binning"):
        scanner.geometry(np.eye(3), np.zeros(3), binning=3)


def test_field_of_view_sphere_just_fits_the_detector(scanner):
    """A sphere of fov_radius_mm at the isocentre subtends exactly the detector's shorter half-width."""
    half_width = min(scanner.det_shape) * scanner.binned_pixel_mm / 2
    cone_half_angle = np.arcsin(scanner.fov_radius_mm / scanner.sod_mm)
    assert np.tan(cone_half_angle) * scanner.sdd_mm == pytest.approx(half_width)
    assert scanner.fov_mm == pytest.approx(min(scanner.det_shape) * scanner.binned_pixel_mm / scanner.magnification)


@pytest.mark.parametrize(
    "kwargs",
    [{"sod_mm": 1300.0}, {"pixel_mm": 0.0}, {"binning": 3}, {"binning": 0}],
)
def test_scanner_rejects_bad_input(kwargs):
    args = {"sod_mm": 300.0, "sdd_mm": 1200.0, "det_rows": 256, "det_cols": 192, "pixel_mm": 1.0}
    args.update(kwargs)
    with pytest.raises(GeometryError):
        ScannerSetup(**args)


def test_scanner_geometry_rejects_bad_pose_shapes(scanner):
    with pytest.raises(GeometryError, match="rotation"):
        scanner.geometry(np.eye(2), np.zeros(3))
    with pytest.raises(GeometryError, match="rotation"):
        scanner.geometry(np.stack([np.eye(3)] * 3), np.zeros((2, 3)))


def test_circular_orbit():
    g = ConeBeamGeometry.circular(n_views=12, sod_mm=300.0, sdd_mm=1200.0, det_shape=(16, 16), pixel_mm=2.0)
    np.testing.assert_allclose(np.linalg.norm(g.src, axis=1), 300.0)
    np.testing.assert_allclose(g.src[:, 2], 0.0, atol=1e-9)
    angles = np.unwrap(np.arctan2(g.src[:, 1], g.src[:, 0]))
    np.testing.assert_allclose(np.diff(angles), 2 * np.pi / 12)
    tilted = ConeBeamGeometry.circular(
        n_views=12, sod_mm=300.0, sdd_mm=1200.0, det_shape=(16, 16), pixel_mm=2.0, tilt_rad=0.3
    )
    normal = np.cross(tilted.src[0], tilted.src[3])
    normal /= np.linalg.norm(normal)
    assert np.degrees(np.arccos(abs(normal[2]))) == pytest.approx(np.degrees(0.3))
    with pytest.raises(GeometryError, match="n_views"):
        ConeBeamGeometry.circular(n_views=0, sod_mm=300.0, sdd_mm=1200.0, det_shape=(16, 16), pixel_mm=2.0)


# ---------------------------------------------------------------- rotations


DIRS = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1), (1, 2, 3), (-0.3, 0.2, -0.9), (1e-10, 0, 1)]


@pytest.mark.parametrize("direction", DIRS)
@pytest.mark.parametrize("roll", [0.0, 0.7, -2.5])
def test_rotation_from_direction_maps_d_to_the_beam(direction, roll):
    r = rotation_from_direction(direction, roll)
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    np.testing.assert_allclose(r @ d, BEAM_AXIS, atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(direction_from_rotation(r), d, atol=1e-12)


@pytest.mark.parametrize("direction", DIRS)
def test_roll_turns_about_the_beam(direction):
    r0 = rotation_from_direction(direction, 0.0)
    r1 = rotation_from_direction(direction, 0.4)
    rel = r1 @ r0.T  # a lab-frame rotation about the beam axis by the roll
    np.testing.assert_allclose(rel @ BEAM_AXIS, BEAM_AXIS, atol=1e-12)
    assert rotation_angle_deg(r0, r1) == pytest.approx(np.degrees(0.4))


def test_roll_zero_maps_z_cross_d_to_lab_y():
    d = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    e = np.cross([0.0, 0.0, 1.0], d)
    np.testing.assert_allclose(rotation_from_direction(d) @ (e / np.linalg.norm(e)), [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("direction", [(0, 0, 0), (np.nan, 0, 1), (np.inf, 0, 0)])
def test_rotation_from_direction_rejects_bad_direction(direction):
    with pytest.raises(GeometryError, match="direction"):
        rotation_from_direction(direction)


def test_rotation_matrix_and_angle():
    r = rotation_matrix([0.0, 0.0, 2.0], np.pi / 2)
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert rotation_angle_deg(np.eye(3), r) == pytest.approx(90.0)
