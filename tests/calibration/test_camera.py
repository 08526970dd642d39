"""The cone-beam view as an OpenCV pinhole: the frame mapping both ways, projections, shadows."""

import cv2
import numpy as np
import pytest

from ctgym.calibration import camera_for, project_points, shadow_ellipses
from ctgym.geometry import ScannerSetup, rotation_from_direction, rotation_matrix


def random_pose(rng):
    rot = rotation_from_direction(rng.normal(size=3), rng.uniform(0, 2 * np.pi))
    return rot, rng.normal(size=3) * 5.0


def test_camera_matches_hand_derivation(scanner):
    cam = camera_for(scanner, 1)
    f = scanner.sdd_mm / scanner.pixel_mm
    rows, cols = scanner.det_rows, scanner.det_cols
    np.testing.assert_allclose(cam.matrix, [[f, 0, (cols - 1) / 2], [0, f, (rows - 1) / 2], [0, 0, 1]], atol=1e-9)
    # camera x right = lab -y (columns run along +y, mirrored), y down = lab -z, z forward = lab +x (the beam)
    np.testing.assert_allclose(cam.rotation, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)
    assert cam.flip_cols
    np.testing.assert_allclose(cam.source_mm, [-scanner.sod_mm, 0, 0])
    binned = camera_for(scanner, 4)
    assert binned.matrix[0, 0] == pytest.approx(f / 4)
    assert binned.det_shape == (rows // 4, cols // 4)


def test_opencv_projection_equals_cone_vec_rays(scanner):
    """Sample -> pixel: cv2.projectPoints with the mapped pose hits the pixel the geometry's ray hits."""
    rng = np.random.default_rng(0)
    cam = camera_for(scanner, 1)
    for _ in range(5):
        rot, t = random_pose(rng)
        pts = rng.uniform(-40, 40, size=(20, 3))
        rvec, tvec = cam.pose_to_opencv(rot, t)
        img, _ = cv2.projectPoints(pts, rvec, tvec, cam.matrix, None)
        rc_cv = cam.to_pixels(img.reshape(-1, 2))
        rc_geom = project_points(scanner.geometry(rot, t, binning=1), pts)[0]
        np.testing.assert_allclose(rc_cv, rc_geom, atol=1e-9)


def test_pixel_rays_project_back_to_their_pixels(scanner):
    """Pixel -> sample: points along the geometry's ray through (r, c) project to (r, c) in OpenCV."""
    rng = np.random.default_rng(1)
    cam = camera_for(scanner, 1)
    rot, t = random_pose(rng)
    geom = scanner.geometry(rot, t, binning=1)
    rows, cols = geom.det_shape
    rc = rng.uniform(0, [rows - 1, cols - 1], size=(12, 2))
    det = geom.det[0] + (rc[:, 1:] - (cols - 1) / 2) * geom.u[0] + (rc[:, :1] - (rows - 1) / 2) * geom.v[0]
    lam = rng.uniform(0.2, 0.4, size=(12, 1))  # between source and isocentre region
    pts = geom.src[0] + lam * (det - geom.src[0])
    rvec, tvec = cam.pose_to_opencv(rot, t)
    img, _ = cv2.projectPoints(pts, rvec, tvec, cam.matrix, None)
    np.testing.assert_allclose(cam.to_pixels(img.reshape(-1, 2)), rc, atol=1e-8)


def test_pose_and_image_point_round_trips(scanner):
    rng = np.random.default_rng(2)
    cam = camera_for(scanner, 1)
    rot, t = random_pose(rng)
    rvec, tvec = cam.pose_to_opencv(rot, t)
    rot2, t2 = cam.pose_from_opencv(rvec, tvec)
    np.testing.assert_allclose(rot2, rot, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-10)
    rvec2, _ = cam.pose_to_opencv(rot2, t2)
    np.testing.assert_allclose(rvec2, rvec, atol=1e-12)
    rc = rng.uniform(0, 255, size=(7, 2))
    np.testing.assert_allclose(cam.to_pixels(cam.to_image_points(rc)), rc, atol=1e-12)
    # The flip is a mirror of the columns only.
    np.testing.assert_allclose(cam.to_image_points([[3.0, 10.0]]), [[255 - 10.0, 3.0]])


def test_unflipped_detector_needs_no_mirror():
    """A detector whose columns run along -y is seen unmirrored: no flip, same K."""

    class Mirrored(ScannerSetup):
        def lab_views(self, n_views=1, binning=None):
            src, det, u, v = super().lab_views(n_views, binning)
            return src, det, -u, v

    sc = Mirrored(300.0, 1200.0, 64, 64, 1.0)
    cam = camera_for(sc, 1)
    assert not cam.flip_cols
    np.testing.assert_allclose(cam.rotation, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)


def test_shadow_ellipse_is_the_rendered_shadow(scanner, oracle):
    """The cone-tangent conic contains exactly the pixels with a positive chord."""
    rng = np.random.default_rng(3)
    rot, t = random_pose(rng)
    geom = scanner.geometry(rot, t, binning=1)
    centres = np.array([[30.0, 10.0, -20.0], [0.0, 0.0, 0.0], [-35.0, 25.0, 30.0]])
    radius = 2.5
    _, _, conics = shadow_ellipses(geom, centres, radius)
    src, ray = oracle.pixel_rays(geom)
    rows, cols = geom.det_shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    q = np.stack([rr, cc, np.ones_like(rr)], axis=-1).astype(np.float64)
    for k, c in enumerate(centres):
        chord = oracle.sphere_chord(src, ray, c, radius)
        inside = np.einsum("...i,ij,...j->...", q, conics[k], q) > 0
        clear = (chord > 1e-3) | (chord == 0)  # ignore rays that graze the rim
        assert np.array_equal(inside[clear], chord[clear] > 0)


def test_shadow_centre_offset_grows_with_cone_angle(scanner):
    """On the axis the ellipse is centred on the projected centre; off axis it is pushed outwards
    by about sdd a^2 sec^2(g) tan(g) (a = asin(R / D)), the cone-beam bias."""
    geom = scanner.geometry(np.eye(3), np.zeros(3), binning=1)
    radius = 2.5
    offsets = []
    for y in (0.0, 20.0, 45.0):
        c = np.array([[0.0, y, 0.0]])
        centre, axes, _ = shadow_ellipses(geom, c, radius)
        proj = project_points(geom, c)[0]
        d = centre[0] - proj[0]
        offsets.append(d[1])  # along the columns (lab y)
        assert abs(d[0]) < 1e-9
        gamma = np.arctan(y / scanner.sod_mm)
        alpha = np.arcsin(radius / np.hypot(scanner.sod_mm, y))
        expect = scanner.sdd_mm * alpha**2 * np.tan(gamma) / np.cos(gamma) ** 2 / scanner.pixel_mm
        assert d[1] == pytest.approx(expect, rel=0.02, abs=1e-9)
        assert axes[0, 0] >= axes[0, 1]
    assert offsets[0] == pytest.approx(0.0, abs=1e-12)
    assert 0 < offsets[1] < offsets[2]


def test_project_points_rejects_points_behind_the_source(scanner):
    from ctgym.errors import GeometryError

    geom = scanner.geometry(rotation_matrix([0, 0, 1], 0.0), np.zeros(3), binning=1)
    with pytest.raises(GeometryError, match="behind the source"):
        project_points(geom, [[-400.0, 0.0, 0.0]])
