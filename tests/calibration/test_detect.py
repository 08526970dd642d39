"""Blob detection, matching and the shadow fit, on exact analytic images."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from ctgym.calibration import detect_blobs, match_blobs, project_points, shadow_ellipses
from ctgym.calibration.blobs import blob_response
from ctgym.calibration.shadow_fit import fit_shadows, window_noise
from ctgym.calibration.templates import render_windows
from ctgym.calibration.windows import extract, make_windows
from ctgym.geometry import rotation_from_direction
from ctgym.samples.chords import holder_body


def windows_for(geom, holder, extra_px=0.0):
    proj = project_points(geom, holder.sphere_centres_mm)[0]
    _, axes, _ = shadow_ellipses(geom, holder.sphere_centres_mm, holder.sphere_radius_mm)
    win = make_windows(proj + extra_px, axes[:, 0] + 1.5 + 3.4, proj, axes[:, 0] + 1.5)
    return proj, axes, win


def test_blob_response_sees_discs_not_edges():
    yy, xx = np.mgrid[0:80, 0:80].astype(np.float32)
    disc = 0.4 * np.sqrt(np.clip(1 - ((yy - 40) ** 2 + (xx - 20) ** 2) / 36.0, 0, None))
    step = np.where(xx > 55, 1.0, 0.0).astype(np.float32)
    ridge = np.exp(-((xx - 70) ** 2) / 4.0).astype(np.float32)  # a thin line, like an edge-on plate
    resp = blob_response((disc + step + ridge).astype(np.float32), 6.0)
    assert resp[40, 20] == resp.max() > 0
    assert resp[:, 45:].max() < 0.05 * resp.max()  # the step and the ridge give (almost) nothing


@pytest.mark.parametrize("body, tol_px", [(False, 0.3), (True, 2.0)])
def test_detect_blobs_finds_the_spheres(scanner, holder, oracle, body, tol_px):
    """Every sphere is found, as one blob, near its projection: to a fraction of a pixel alone, to
    within the matching gate (3.6 px) with the disc's faces and rim crossing some shadows."""
    rng = np.random.default_rng(0)
    _, _, r_real, t_real = oracle.pose_pair(rng, direction=(0.3, 0.2, 1.0))
    geom = scanner.geometry(r_real, t_real, binning=1)
    img = oracle.render(geom, holder, body=body)
    proj, axes, _ = windows_for(geom, holder)
    blobs = detect_blobs(img, float(np.median(axes[:, 0])), proj, n_reference=4)
    assert np.all(blobs.label_at >= 0) and len(np.unique(blobs.label_at)) == len(proj)
    found = blobs.centre_rc[blobs.label_at]
    assert np.abs(found - proj).max() < tol_px
    assert np.all(blobs.single[blobs.label_at])


def test_match_blobs_gates_and_ignores_extras():
    pred = np.array([[10.0, 10.0], [40.0, 10.0], [10.0, 40.0]])
    blobs = np.array([[10.8, 40.3], [70.0, 70.0], [9.5, 10.4], [41.0, 12.5]])  # shuffled, one extra
    np.testing.assert_array_equal(match_blobs(pred, blobs, gate_px=3.0), [2, 3, 0])
    np.testing.assert_array_equal(match_blobs(pred, blobs, gate_px=2.0), [2, -1, 0])  # too far: missing
    np.testing.assert_array_equal(match_blobs(pred, blobs[[1]], gate_px=3.0), [-1, -1, -1])
    assert match_blobs(pred, np.zeros((0, 2)), 3.0).tolist() == [-1, -1, -1]


@pytest.mark.parametrize("body", [False, True])
def test_fit_shadows_measures_a_known_shift(scanner, holder, bare_holder, oracle, body):
    """Templates rendered at a pose whose projections are off by a known amount report that
    amount; at the true pose they report zero. The body, when in the image, is in the model."""
    rng = np.random.default_rng(1)
    _, _, r_real, t_real = oracle.pose_pair(rng, direction=(0.2, -0.3, 1.0))
    model = holder if body else bare_holder
    img = oracle.render(scanner.geometry(r_real, t_real, binning=1), holder, body=body)
    geom_true = scanner.geometry(r_real, t_real, binning=1)
    geom_off = scanner.geometry(r_real, t_real + np.array([0.0, 0.06, -0.04]), binning=1)  # ~0.15 / 0.1 px
    off = project_points(geom_true, holder.sphere_centres_mm)[0] - project_points(geom_off, holder.sphere_centres_mm)[0]
    # One linearised step: exact at the truth, a 0.1-0.15 px offset to within a quarter (the
    # calibration iterates).
    for geom, expect, tol in ((geom_true, np.zeros_like(off), 2e-3), (geom_off, off, 0.01 + 0.25 * np.abs(off))):
        _, _, win = windows_for(geom, holder)
        sp, bd = render_windows(geom, holder.sphere_centres_mm, holder.sphere_radius_mm, win, holder_body(model))
        fit = fit_shadows(extract(img, win), sp, win, bd if body else None)
        ok = fit.kept > 0.9  # spheres whose windows another shadow does not crowd
        assert ok.sum() >= 4
        assert np.all(np.abs(fit.shift_rc[ok] - expect[ok]) <= (tol[ok] if np.ndim(tol) else tol))
        assert np.all(fit.misfit[ok] < 0.05)


def test_window_noise_is_blind_to_edges():
    rng = np.random.default_rng(2)
    xx = np.mgrid[0:25, 0:25][1]
    values = np.stack([np.where(xx > 12, 1.0, 0.0), np.zeros((25, 25))]) + rng.normal(0, 0.05, (2, 25, 25))
    noise = window_noise(values, np.ones_like(values, dtype=bool))
    np.testing.assert_allclose(noise, 0.05, rtol=0.2)
    assert window_noise(np.stack([np.where(xx > 12, 1.0, 0.0)]), np.ones((1, 25, 25), bool))[0] < 1e-12


def test_blurred_templates_match_a_blurred_image(scanner, holder, oracle):
    """render_windows(blur) equals the oracle image blurred by the same Gaussian (away from the
    image border), for the spheres alone and for the body (pixel means)."""
    geom = scanner.geometry(rotation_from_direction((0.0, 0.2, 1.0), 0.3), np.zeros(3), binning=1)  # a ring
    sharp = oracle.render(geom, holder)
    body_only = oracle.render(geom, holder, hide=range(8))
    body_px = oracle.render(geom, holder, hide=range(8), subpixels=2)  # the body: 2 x 2 sub-rays (at its rims)
    proj, _, win = windows_for(geom, holder)
    sp, bd = render_windows(geom, holder.sphere_centres_mm, holder.sphere_radius_mm, win, holder_body(holder), 1.3)
    spheres_img = gaussian_filter((sharp - body_only) / (oracle.mu_al - oracle.mu_pom), 1.3, truncate=3.0)
    body_img = gaussian_filter(body_px / oracle.mu_pom, 1.3, truncate=3.0)
    for k in range(len(proj)):
        mask = win.mask[k] & (extract(spheres_img, win)[k] > 0) & (np.hypot(win.dr[k], win.dc[k]) < 8)
        alone = extract(spheres_img, win)[k]
        np.testing.assert_allclose(sp[0, k][mask], alone[mask], atol=0.02)  # mm; neighbours excluded by mask
        np.testing.assert_allclose(bd[0, 0, k], extract(body_img, win)[k], atol=0.02)
