"""pose_bound: no estimator beats it, it counts photons, the prior tightens it, bad input is refused."""

import numpy as np
import pytest
import torch

from ctgym.calibration import calibrate
from ctgym.calibration.bound import arm_prior, expected_image, pose_bound
from ctgym.calibration.fusion import rotation_vector
from ctgym.config import load_config
from ctgym.ct.physics import SPHERE_SUBPIXELS, simulate
from ctgym.errors import ConfigError, GeometryError
from ctgym.geometry import BEAM_AXIS, rotation_from_direction, rotation_matrix
from ctgym.samples import get_sample

# A view of paper sample 1 in which calibrate uses all eight spheres of every noisy image (a side
# view from below: the sample's shadow clears the rings, and no two shadows overlap).
DIRECTION, ROLL = (1.0, 0.5, -0.8), 1.0
T_REAL = np.array([0.1, -0.2, 0.05])


@pytest.fixture(scope="module")
def sample():
    return get_sample("paper-1")


@pytest.fixture(scope="module")
def mono():
    """The fast scale, monochromatic (calibrate's shadow model is then exact) and image only."""
    return load_config(
        "fast", {"physics.polychromatic": False, "calibration.prior_deg": None, "calibration.prior_mm": None}
    )


@pytest.fixture(scope="module")
def pose():
    return rotation_from_direction(DIRECTION, ROLL), T_REAL


@pytest.fixture(scope="module")
def bound(sample, mono, pose):
    return pose_bound(sample, mono.scanner.setup(), *pose, mono)


@pytest.mark.slow  # 40 calibrations of full-resolution images; the bound's own checks below stay in CI
def test_calibration_cannot_beat_the_bound(sample, mono, pose, bound):
    """40 noisy images of one pose, calibrated from the image alone: along the best- and the
    worst-determined directions of the bound (a rotation about the beam; the translation
    along the beam) the estimator's variance is at least the bound's (Monte Carlo error of 40
    draws: a ratio of 0.6 is 1.8 standard errors below 1) and within 3x of it. Measured at this
    pose with seeds 0 and 1: 1.0 to 1.7 (calibrate fits backgrounds and amplitudes too)."""
    scanner = mono.scanner.setup()
    r_real, t_real = pose
    r_cmd = rotation_matrix([1.0, 2.0, 3.0], np.radians(0.08)) @ r_real  # a start off the real pose
    t_cmd = t_real + np.array([0.15, -0.1, 0.2])
    geom = scanner.geometry(r_real, t_real, binning=1)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(40):
        img = simulate(sample, geom, mono, rng, device="cpu").projections[0]
        res = calibrate(img, sample, scanner, r_cmd, t_cmd, mono.calibration)
        assert res.n_spheres == 8
        errs.append(np.r_[rotation_vector(res.rotation @ r_real.T), res.translation_mm - t_real])
    emp = np.cov(np.array(errs).T)  # (6, 6) about the estimates' mean: the CRB bounds the variance
    values, vectors = np.linalg.eigh(bound.covariance)
    best, worst = vectors[:, 0], vectors[:, -1]
    assert np.linalg.norm(best[:3]) > 0.99 and abs(worst[3:] @ BEAM_AXIS) > 0.98  # what the docstring says
    for e, v in ((best, values[0]), (worst, values[-1])):
        ratio = float(e @ emp @ e) / float(v)
        assert 0.6 <= ratio <= 3.0, ratio


def test_bound_is_the_inverse_fisher_and_consistent(bound):
    np.testing.assert_allclose(bound.covariance @ bound.fisher, np.eye(6), atol=1e-8)
    assert np.all(bound.prior_precision == 0)
    sd = np.sqrt(np.diag(bound.covariance))
    np.testing.assert_allclose(bound.rotation_sd_deg, np.degrees(sd[:3]))
    np.testing.assert_allclose(bound.translation_sd_mm, sd[3:])
    assert bound.along_beam_sd_mm == pytest.approx(sd[3])
    assert bound.across_beam_rms_mm == pytest.approx(np.hypot(sd[4], sd[5]))
    # The translation along the beam, which only the magnification shows, is the weakest.
    assert bound.along_beam_sd_mm > 3 * max(sd[4], sd[5])
    assert 500 < bound.pixels < 5000  # the eight shadows' pixels, not the detector's 65536


def test_error_draws_have_the_bound_statistics(bound):
    """Medians of the error sizes of draws from N(0, C): |N(0, s^2)| has median 0.6745 s."""
    a = bound.draw_errors(np.random.default_rng(3), 20000)
    b = bound.draw_errors(np.random.default_rng(3), 20000)
    np.testing.assert_array_equal(a.rotation_deg, b.rotation_deg)  # seeded
    assert np.median(a.along_beam_mm) == pytest.approx(0.6745 * bound.along_beam_sd_mm, rel=0.03)
    assert np.all(a.translation_mm >= a.along_beam_mm) and np.all(a.translation_mm >= a.across_beam_mm)
    np.testing.assert_allclose(a.translation_mm, np.hypot(a.along_beam_mm, a.across_beam_mm))
    assert np.mean(a.rotation_deg**2) == pytest.approx(np.sum(bound.rotation_sd_deg**2), rel=0.05)


def test_model_at_the_pose_is_the_simulated_image(sample, pose):
    """With simulate's sub-rays the bound's expected image is simulate's noise-free,
    scatter-free image (polychromatic here: the spectrum goes through the same
    measure_from_paths). The bound leaves scatter out: a smooth background over the whole
    panel that carries no information on the pose."""
    cfg = load_config("fast", {"physics.noise": False, "physics.scatter": False})
    scanner = cfg.scanner.setup()
    sim = simulate(sample, scanner.geometry(*pose, binning=1), cfg, None, device="cpu").projections[0]
    img = expected_image(sample, scanner, *pose, cfg, subpixels=SPHERE_SUBPIXELS)
    np.testing.assert_allclose(img, sim.to(torch.float64).numpy(), rtol=0, atol=1e-6)
    moved = expected_image(sample, scanner, *pose, cfg, np.r_[0.0, 0.0, 0.0, 0.0, 0.3, 0.0], subpixels=SPHERE_SUBPIXELS)
    changed = np.abs(moved - img) > 1e-6
    assert 200 < changed.sum() < 5000  # only the spheres' shadows moved


def test_jacobian_steps_and_sub_rays_are_converged(sample, mono, pose, bound):
    scanner = mono.scanner.setup()
    half = pose_bound(sample, scanner, *pose, mono, step_px=0.025)
    coarse = pose_bound(sample, scanner, *pose, mono, subpixels=8)
    for other in (half, coarse):
        np.testing.assert_allclose(np.sqrt(np.diag(other.covariance)), np.sqrt(np.diag(bound.covariance)), rtol=0.02)


def test_fisher_counts_photons(sample, pose):
    """Without electronic noise the Fisher information is proportional to the photons. With it,
    doubling the photons gains more than twice: the electronic noise's share of the variance
    shrinks (``4 (lambda + s^2) / (2 lambda + s^2)`` per pixel)."""

    def fisher(photons, electronic):
        cfg = load_config("fast", {"physics.photons_per_pixel": photons, "physics.electronic_noise": electronic})
        return pose_bound(sample, cfg.scanner.setup(), *pose, cfg).fisher

    np.testing.assert_allclose(fisher(4e4, 0.0), 2.0 * fisher(2e4, 0.0), rtol=1e-9)
    ratio = np.diag(fisher(4e4, 20.0)) / np.diag(fisher(2e4, 20.0))
    assert np.all(ratio > 2.1) and np.all(ratio < 4.0), ratio


def test_prior_tightens_image_and_prior(sample, mono, pose, bound):
    prior = arm_prior(mono.robot)
    assert prior == pytest.approx((np.radians(0.1) / np.sqrt(3.0), 0.2))
    post = pose_bound(sample, mono.scanner.setup(), *pose, mono, prior=prior)
    np.testing.assert_allclose(post.fisher, bound.fisher)
    p_cov = np.diag(np.r_[np.full(3, prior[0] ** 2), np.full(3, prior[1] ** 2)])
    for wider in (p_cov, bound.covariance):  # Loewner order: wider - post is positive semi-definite
        assert np.linalg.eigvalsh(wider - post.covariance)[0] > -1e-15
        assert np.all(np.diag(post.covariance) < np.diag(wider))
    np.testing.assert_allclose(np.linalg.inv(post.covariance), bound.fisher + np.linalg.inv(p_cov), rtol=1e-8)


def test_holder_body_adds_information(sample, pose):
    """Moving the whole holder, the disc's and stem's long edges inform the pose too."""
    cfg = load_config("fast")
    scanner = cfg.scanner.setup()
    spheres = pose_bound(sample, scanner, *pose, cfg, subpixels=4)
    holder = pose_bound(sample, scanner, *pose, cfg, parts="holder", subpixels=4)
    assert holder.pixels > 5 * spheres.pixels
    assert holder.along_beam_sd_mm < 0.5 * spheres.along_beam_sd_mm


def test_bad_input_is_refused(sample, mono, pose):
    scanner = mono.scanner.setup()
    r, t = pose
    with pytest.raises(GeometryError, match="rotation"):
        pose_bound(sample, scanner, 1.01 * r, t, mono)
    with pytest.raises(GeometryError, match="det"):
        pose_bound(sample, scanner, r @ np.diag([1.0, 1.0, -1.0]), t, mono)  # a reflection
    with pytest.raises(GeometryError, match="translation_mm"):
        pose_bound(sample, scanner, r, t[:2], mono)
    with pytest.raises(ConfigError, match=r"parts must be one of \('spheres', 'holder'\), got 'body'"):
        pose_bound(sample, scanner, r, t, mono, parts="body")
    with pytest.raises(ConfigError, match="prior"):
        pose_bound(sample, scanner, r, t, mono, prior=(0.0, 0.2))
    with pytest.raises(ConfigError, match="prior"):
        pose_bound(sample, scanner, r, t, mono, prior=0.2)
    with pytest.raises(ConfigError, match="step_px"):
        pose_bound(sample, scanner, r, t, mono, step_px=0.0)
    with pytest.raises(ConfigError, match="pose_error_deg"):
        arm_prior(mono.robot.model_copy(update={"pose_error_deg": 0.0}))
