"""calibrate end to end on exact analytic images: accuracy, robustness, and refusing bad views."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ctgym.calibration import calibrate, calibrated_or_commanded
from ctgym.errors import CalibrationError, GeometryError
from ctgym.geometry import rotation_angle_deg

# Views within about 30 deg of the holder's axis: the rings are seen face on, all eight spheres
# apart whatever the roll (the tests check it).
CLEAR_VIEWS = [(0.3, 0.2, 1.0), (-0.2, 0.4, -1.0), (0.4, -0.3, 0.9), (-0.5, -0.1, -1.0)]


def errors(res, r_real, t_real):
    return rotation_angle_deg(res.rotation, r_real), float(np.linalg.norm(res.translation_mm - t_real))


@pytest.mark.parametrize("direction", CLEAR_VIEWS)
def test_noise_free_pose_is_exact(scanner, holder, cfg, oracle, direction):
    rng = np.random.default_rng(10)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, direction)
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder)
    res = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    rot_err, tr_err = errors(res, r_real, t_real)
    assert rot_err < 0.005 and tr_err < 0.005
    assert res.n_spheres == 8 and res.spheres == tuple(range(8)) and res.calibrated
    assert res.reprojection_px < 0.01
    expect = scanner.geometry(res.rotation, res.translation_mm)  # at the scanner's binning
    assert res.geometry.det_shape == scanner.det_shape
    np.testing.assert_allclose(res.geometry.to_astra_vec(), expect.to_astra_vec())


def test_noise_free_without_prior_or_body(scanner, bare_holder, cfg, oracle):
    """Image only (no prior), and a holder model without body parts on a body-free image."""
    rng = np.random.default_rng(11)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[0])
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), bare_holder, body=False)
    c = cfg.calibration.model_copy(update={"prior_deg": None, "prior_mm": None})
    rot_err, tr_err = errors(calibrate(img, bare_holder, scanner, r_cmd, t_cmd, c), r_real, t_real)
    assert rot_err < 0.005 and tr_err < 0.005


def test_noisy_calibration_beats_a_poor_arm(scanner, holder, cfg, oracle):
    """With Poisson noise of the fast config (1250 photons per raw pixel) and an arm ten times
    worse than the default (0.5 deg, 1 mm), the calibrated pose is far closer to the real one."""
    rng = np.random.default_rng(12)
    c = cfg.calibration.model_copy(update={"prior_deg": 0.5, "prior_mm": 1.0, "gate_mm": 4.0})
    cal_rot, cmd_rot, cal_tr, cmd_tr = [], [], [], []
    for direction in CLEAR_VIEWS * 2:
        r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, direction, err_deg=0.5, err_mm=1.0)
        img = oracle.noisy(oracle.render(scanner.geometry(r_real, t_real, binning=1), holder), rng)
        rot_err, tr_err = errors(calibrate(img, holder, scanner, r_cmd, t_cmd, c), r_real, t_real)
        cal_rot.append(rot_err)
        cal_tr.append(tr_err)
        cmd_rot.append(rotation_angle_deg(r_cmd, r_real))
        cmd_tr.append(np.linalg.norm(t_cmd - t_real))
    assert np.median(cal_rot) < 0.15 < np.median(cmd_rot)
    assert np.median(cal_tr) < 0.3 < np.median(cmd_tr)


def test_extra_blob_is_ignored(scanner, holder, cfg, oracle):
    """A sphere-like blob that is not in the model (here 4 mm aluminium well outside the holder's
    shadows) changes nothing: not one bit of the result."""
    rng = np.random.default_rng(13)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[0])
    geom = scanner.geometry(r_real, t_real, binning=1)
    base = calibrate(oracle.render(geom, holder), holder, scanner, r_cmd, t_cmd, cfg.calibration)
    extra = ((np.asarray(r_real).T @ np.array([0.0, 0.0, 35.0]) + 0.0, 2.0, oracle.mu_al),)  # above the sample
    res = calibrate(oracle.render(geom, holder, extra_spheres=extra), holder, scanner, r_cmd, t_cmd, cfg.calibration)
    np.testing.assert_array_equal(res.rotation, base.rotation)
    np.testing.assert_array_equal(res.translation_mm, base.translation_mm)


def test_extra_blob_next_to_a_sphere_does_not_bend_the_pose(scanner, holder, cfg, oracle):
    """A blob a little outside the matching gate of a sphere: never matched; the pose stays exact."""
    rng = np.random.default_rng(14)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[1])
    c0 = holder.sphere_centres_mm[0]
    extra = ((c0 + np.asarray(r_real).T @ np.array([0.0, 7.0, 0.0]), 2.5, oracle.mu_al),)  # 7 mm across the beam
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder, extra_spheres=extra)
    res = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    rot_err, tr_err = errors(res, r_real, t_real)
    assert rot_err < 0.01 and tr_err < 0.01


def test_missing_sphere_is_left_out(scanner, holder, cfg, oracle):
    rng = np.random.default_rng(15)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[2])
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder, hide=(3,))
    res = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    assert 3 not in res.spheres and res.n_spheres == 7
    rot_err, tr_err = errors(res, r_real, t_real)
    assert rot_err < 0.005 and tr_err < 0.005


def test_overlapping_spheres_raise(scanner, cfg, oracle):
    """Spheres that pairwise line up along the beam: every pair's shadows merge."""
    centres = np.array(
        [
            [-12, 20, -25],
            [12, 20.8, -24.6],
            [-12, -20, -22],
            [12, -19.2, -22.4],
            [-12, 0, -35],
            [12, 0.6, -35.5],
            [-10, 30, -15],
            [10, 30.5, -15.4],
        ],
        dtype=float,
    )
    holder = SimpleNamespace(sphere_centres_mm=centres, sphere_radius_mm=2.5)
    r = np.eye(3)  # beam along the sample's x: each pair overlaps
    img = oracle.render(scanner.geometry(r, np.zeros(3), binning=1), holder, body=False)
    with pytest.raises(CalibrationError, match="overlaps sphere"):
        calibrate(img, holder, scanner, r, np.zeros(3), cfg.calibration)


def test_spheres_behind_an_absorber_raise(scanner, holder, cfg, oracle):
    """A thick tungsten-like slab starves most spheres of photons: refused, never guessed."""
    rng = np.random.default_rng(16)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, (0.0, 0.0, 1.0))  # looking down the holder axis
    # A slab across the beam, in front of the holder, covering all but the ring's edge.
    slab = ((np.array([-60.0, -60.0, 10.0]), np.array([60.0, 60.0, 20.0]), 1.5),)
    geom = scanner.geometry(r_real, t_real, binning=1)
    img = oracle.noisy(oracle.render(geom, holder, slabs=slab), rng)
    with pytest.raises(CalibrationError, match="spheres usable"):
        calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)


def test_partly_hidden_sphere_never_bends_the_pose(scanner, holder, cfg, oracle):
    """A plate (not in the model) whose edge, seen from the source, cuts across sphere 0's
    shadow: that sphere is refused, and the pose from the others is exact."""
    rng = np.random.default_rng(17)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, (0.0, 0.0, 1.0), err_deg=0.0, err_mm=0.0)
    c0 = holder.sphere_centres_mm[0]
    # Looking down the holder's axis: a plate above the holder covering x > x0 in the image.
    slab = ((np.array([c0[0], -60.0, 0.0]), np.array([c0[0] + 60.0, 60.0, 4.0]), 0.3),)
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder, slabs=slab)
    try:
        res = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    except CalibrationError:
        return
    assert 0 not in res.spheres
    rot_err, tr_err = errors(res, r_real, t_real)
    assert rot_err < 0.005 and tr_err < 0.005


def test_wrong_holder_model_raises(scanner, holder, cfg, oracle):
    """Spheres 1 mm from where the model has them: no pose fits them all; refused."""
    rng = np.random.default_rng(18)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[0])
    moved = holder.sphere_centres_mm.copy()
    moved[[1, 4, 6]] += np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.5], [0.0, 0.8, -0.8]])
    real = SimpleNamespace(sphere_centres_mm=moved, sphere_radius_mm=holder.sphere_radius_mm)
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), real)
    c = cfg.calibration.model_copy(update={"min_spheres": 6})
    with pytest.raises(CalibrationError):
        calibrate(img, holder, scanner, r_cmd, t_cmd, c)


def test_calibration_can_be_switched_off(scanner, holder, cfg, oracle):
    rng = np.random.default_rng(19)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[0])
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder)
    off = cfg.calibration.model_copy(update={"enabled": False})
    res = calibrated_or_commanded(img, holder, scanner, r_cmd, t_cmd, off)
    assert not res.calibrated and res.n_spheres == 0 and np.isnan(res.reprojection_px)
    assert res.geometry == scanner.geometry(r_cmd, t_cmd)
    on = calibrated_or_commanded(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    assert on.calibrated and rotation_angle_deg(on.rotation, r_real) < 0.005
    # Switched off, even an image without any sphere is accepted (there is nothing to check).
    assert not calibrated_or_commanded(np.zeros_like(img), holder, scanner, r_cmd, t_cmd, off).calibrated


def test_inputs_torch_and_determinism(scanner, holder, cfg, oracle):
    rng = np.random.default_rng(20)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[3])
    img = oracle.noisy(oracle.render(scanner.geometry(r_real, t_real, binning=1), holder), rng)
    a = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    b = calibrate(torch.from_numpy(img.astype(np.float32))[None], holder, scanner, r_cmd, t_cmd, cfg.calibration)
    c = calibrate(img, holder, scanner, r_cmd, t_cmd, cfg.calibration)
    np.testing.assert_array_equal(a.rotation, c.rotation)  # same input, same bits
    assert rotation_angle_deg(a.rotation, b.rotation) < 1e-3  # float32 rounding of the image only
    with pytest.raises(GeometryError, match="raw-resolution image"):
        calibrate(img[::4, ::4], holder, scanner, r_cmd, t_cmd, cfg.calibration)
    with pytest.raises(CalibrationError, match="spheres usable"):
        calibrate(np.zeros_like(img), holder, scanner, r_cmd, t_cmd, cfg.calibration)


def test_fine_detector_works_binned_and_stays_exact(holder, cfg, oracle):
    """Shadows ~48 raw px in radius: the calibration works on the image binned 2 x 2 and still
    reports raw pixels, and the pose stays exact."""
    from ctgym.calibration.pose import _working_binning
    from ctgym.geometry import ScannerSetup

    fine = ScannerSetup(300.0, 1200.0, 1536, 1536, 0.2109375, binning=8)
    assert _working_binning(fine, 47.4) == 2
    assert _working_binning(cfg.scanner.setup(), 6.7) == 1
    rng = np.random.default_rng(21)
    r_cmd, t_cmd, r_real, t_real = oracle.pose_pair(rng, CLEAR_VIEWS[0])
    # Pixel centres (2.4e6 pixels): at this pixel size the point-sampled rims are off by little.
    img = oracle.render(fine.geometry(r_real, t_real, binning=1), holder, subpixels=1)
    res = calibrate(img, holder, fine, r_cmd, t_cmd, cfg.calibration)
    rot_err, tr_err = errors(res, r_real, t_real)
    assert rot_err < 0.005 and tr_err < 0.005
    assert res.geometry.det_shape == (192, 192) and res.reprojection_px < 0.02


def _overlap_depths(geom, holder):
    """``(N, N)`` how deep each pair of shadows overlaps, pixels (negative: apart)."""
    from ctgym.calibration import project_points, shadow_ellipses

    proj = project_points(geom, holder.sphere_centres_mm)[0]
    a = shadow_ellipses(geom, holder.sphere_centres_mm, holder.sphere_radius_mm)[1][:, 0]
    dist = np.linalg.norm(proj[:, None] - proj[None], axis=2)
    depth = a[:, None] + a[None, :] - dist
    np.fill_diagonal(depth, -np.inf)
    return depth


def test_slightly_overlapping_shadows_are_used_and_exact(scanner, holder, cfg, oracle):
    """Two shadows overlapping by 0.5 - 1.5 px (the neighbour is in each window's model): both
    spheres are used and the pose is exact; overlapping deeper than 2 px, neither is."""
    from ctgym.geometry import rotation_from_direction

    rng = np.random.default_rng(22)
    for _ in range(5000):  # a side view where exactly one pair overlaps a little
        r = rotation_from_direction(rng.normal(size=3) * [1, 1, 0.2], rng.uniform(0, 2 * np.pi))
        depth = _overlap_depths(scanner.geometry(r, np.zeros(3), binning=1), holder)
        if np.sum((depth > 0.5) & (depth < 1.5)) == 2 and np.sum(depth > -1.0) == 2:
            break
    else:
        pytest.fail("no view with one slightly overlapping pair")
    i, j = np.argwhere(depth > 0.5)[0]
    t_real = np.array([0.05, -0.08, 0.04])
    img = oracle.render(scanner.geometry(r, t_real, binning=1), holder)
    res = calibrate(img, holder, scanner, r, np.zeros(3), cfg.calibration)
    assert i in res.spheres and j in res.spheres
    rot_err, tr_err = errors(res, r, t_real)
    assert rot_err < 0.005 and tr_err < 0.005
    for _ in range(5000):  # and one where a pair overlaps by more than 2.5 px
        r = rotation_from_direction(rng.normal(size=3) * [1, 1, 0.2], rng.uniform(0, 2 * np.pi))
        depth = _overlap_depths(scanner.geometry(r, np.zeros(3), binning=1), holder)
        if np.sum(depth > 2.5) == 2 and np.sum(depth > -1.0) == 2:
            break
    else:
        pytest.fail("no view with one deeply overlapping pair")
    i, j = np.argwhere(depth > 2.5)[0]
    res = calibrate(
        oracle.render(scanner.geometry(r, np.zeros(3), binning=1), holder),
        holder,
        scanner,
        r,
        np.zeros(3),
        cfg.calibration,
    )
    assert i not in res.spheres and j not in res.spheres
