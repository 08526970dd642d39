"""ScoreMap, coarse -> dense transfer, disc update and the inverse-power distribution."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest

from ctgym.sphere import (
    OBSERVATION_MAP_KEYS,
    Outcome,
    ScoreMap,
    coarse_parent,
    inverse_power_probabilities,
    nside_from_npix,
)


def _scout(rng: np.random.Generator, nside: int = 3) -> ScoreMap:
    """A coarse map with acquired, unreachable, failed and never-attempted pixels."""
    m = ScoreMap(nside)
    kinds = rng.choice(
        [Outcome.ACQUIRED, Outcome.UNREACHABLE, Outcome.HARDWARE_FAILURE, Outcome.CALIBRATION_FAILURE, 0],
        size=m.npix,
        p=[0.7, 0.15, 0.05, 0.05, 0.05],
    )
    for p, k in enumerate(kinds):
        if k:
            m.set_outcome(p, Outcome(k))
    acq = np.flatnonzero(m.acquired)
    m.set_scores(acq, rng.uniform(100, 600, acq.size).round())
    return m


def test_outcome_values():
    assert [int(o) for o in Outcome] == [0, 1, 2, 3, 4]
    assert Outcome.NOT_ATTEMPTED == 0 and Outcome.CALIBRATION_FAILURE == 4


def test_nside_from_npix():
    assert [nside_from_npix(n) for n in (12, 108, 768, 972, 4332)] == [1, 3, 8, 9, 19]
    with pytest.raises(ValueError, match="4331"):
        nside_from_npix(4331)


def test_direction_and_pixel_round_trip():
    m = ScoreMap(19)
    d = m.directions()
    assert d.shape == (4332, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(m.pixel_of(d), np.arange(m.npix))
    assert m.pixel_of(3.0 * d[100]) == 100
    # RING: pixel 0 is at the north pole cap, the last at the south.
    assert d[0, 2] > 0.99 and d[-1, 2] < -0.99
    with pytest.raises(ValueError, match="4332"):
        m.direction(4332)


def test_coarse_parent_partitions_dense_sphere_and_contains_centres():
    for nc, nd in ((3, 19), (3, 8), (2, 4), (3, 3)):
        parent = coarse_parent(nc, nd)
        npix_c, npix_d = 12 * nc**2, 12 * nd**2
        assert parent.shape == (npix_d,)
        # every dense pixel is assigned exactly once, and every coarse pixel gets children
        counts = np.bincount(parent, minlength=npix_c)
        assert counts.sum() == npix_d and counts.min() >= 1
        if nc == nd:
            np.testing.assert_array_equal(parent, np.arange(npix_d))
        # the parent contains the dense centre: its own pixel lookup agrees and the distance to
        # the parent centre is at most the coarse pixel's maximum radius
        vd = np.stack(hp.pix2vec(nd, np.arange(npix_d), nest=False), axis=1)
        vc = np.stack(hp.pix2vec(nc, parent, nest=False), axis=1)
        ang = np.arccos(np.clip((vd * vc).sum(1), -1, 1))
        assert ang.max() <= hp.max_pixrad(nc) + 1e-12
    # Nside 3 -> 19: about 4332/108 = 40.1 children per coarse pixel
    counts = np.bincount(coarse_parent(3, 19), minlength=108)
    assert 30 <= counts.min() and counts.max() <= 50


def test_from_coarse_zero_policy():
    rng = np.random.default_rng(0)
    coarse = _scout(rng)
    dense = ScoreMap.from_coarse(coarse, 19, unreachable="zero")
    parent = coarse_parent(3, 19)
    acq = coarse.acquired[parent]
    np.testing.assert_array_equal(dense.scores[acq], coarse.scores[parent][acq])
    assert not dense.attempted.any()
    unr = coarse.outcome[parent] == Outcome.UNREACHABLE
    np.testing.assert_array_equal(dense.prior_unreachable, unr)
    np.testing.assert_array_equal(dense.unreachable, unr)
    np.testing.assert_array_equal(dense.valid, ~unr)
    # failed or never-attempted coarse pixels leave their children undefined but unmasked
    np.testing.assert_array_equal(dense.known, acq)
    other = ~acq & ~unr
    assert other.any() and dense.valid[other].all()
    w = dense.weights(20)
    assert np.all(w[~acq] == 0) and w.sum() == pytest.approx(1.0)


def test_from_coarse_positive_policy():
    rng = np.random.default_rng(1)
    coarse = _scout(rng)
    top = np.nanmax(coarse.scores)
    dense = ScoreMap.from_coarse(coarse, 19, unreachable="positive")
    unr = coarse.outcome[coarse_parent(3, 19)] == Outcome.UNREACHABLE
    assert unr.any()
    assert not dense.prior_unreachable.any() and dense.valid.all()
    np.testing.assert_array_equal(dense.scores[unr], top)
    w = dense.weights(1)
    assert np.all(w[unr] > 0)
    dense2 = ScoreMap.from_coarse(coarse, 19, unreachable="positive", fill_score=7.0)
    np.testing.assert_array_equal(dense2.scores[unr], 7.0)
    with pytest.raises(ValueError, match="'nope'"):
        ScoreMap.from_coarse(coarse, 19, unreachable="nope")
    with pytest.raises(ValueError, match="nside"):
        ScoreMap.from_coarse(coarse, 2)


def _disc_size(nside: int, pixel: int, r_deg: float) -> int:
    m = ScoreMap(nside)
    m.set_outcome(pixel, Outcome.ACQUIRED)
    return m.disc_update(pixel, 1.0, np.radians(r_deg)).size


@pytest.mark.parametrize("r_deg, paper, tol", [(5, 8, 1), (10, 32, 2), (15, 78, 8)])
def test_disc_sizes_match_paper(r_deg, paper, tol):
    # Averaged over a spread of pixels on the Nside 19 sphere, centre excluded. The paper's 78
    # for 15 deg is above the 73.8 pixels a 15 deg cap's area holds, hence the wider tolerance.
    pixels = np.arange(0, 4332, 97)
    sizes = np.array([_disc_size(19, p, r_deg) for p in pixels])
    assert abs(np.median(sizes) - paper) <= tol
    area_pixels = 2 * np.pi * (1 - np.cos(np.radians(r_deg))) / (4 * np.pi / 4332)
    assert abs(sizes.mean() + 1 - area_pixels) <= 0.05 * area_pixels + 1


def test_disc_update_semantics():
    m = ScoreMap(19)
    p = 2000
    centre = m.direction(p)
    r = np.radians(10)
    m.set_outcome(p, Outcome.ACQUIRED)
    m.set_scores([p], [50.0])
    # an attempted neighbour keeps its score
    ang = np.arccos(np.clip(m.directions() @ centre, -1, 1))
    inside = np.flatnonzero((ang <= r) & (np.arange(m.npix) != p))
    m.set_outcome(int(inside[0]), Outcome.HARDWARE_FAILURE)
    m.set_scores([inside[0]], [999.0])
    updated = m.disc_update(p, 123.0, r)
    # non-inclusive: exactly the un-attempted pixels whose centres are within r, centre excluded
    np.testing.assert_array_equal(np.sort(updated), inside[1:])
    assert np.all(m.scores[inside[1:]] == 123.0)
    assert m.scores[inside[0]] == 999.0 and m.scores[p] == 50.0
    outside = np.ones(m.npix, bool)
    outside[inside] = outside[p] = False
    assert np.isnan(m.scores[outside]).all()
    # a disc smaller than the pixel spacing holds no neighbour
    assert m.disc_update(p, 1.0, np.radians(0.5)).size == 0


def test_outcomes_and_masks():
    m = ScoreMap(2)
    m.set_outcome(0, Outcome.ACQUIRED)
    m.set_outcome(1, Outcome.UNREACHABLE)
    m.set_outcome(2, Outcome.HARDWARE_FAILURE)
    m.set_outcome(3, Outcome.CALIBRATION_FAILURE)
    assert list(np.flatnonzero(m.attempted)) == [0, 1, 2, 3]
    assert list(np.flatnonzero(m.failed)) == [2, 3]
    assert list(np.flatnonzero(m.unreachable)) == [1]
    assert not m.valid[:4].any() and m.valid[4:].all()
    with pytest.raises(ValueError, match="already attempted"):
        m.set_outcome(0, Outcome.ACQUIRED)
    with pytest.raises(ValueError):
        m.set_outcome(5, Outcome.NOT_ATTEMPTED)
    with pytest.raises(ValueError, match="finite"):
        m.set_scores([4], [np.nan])
    with pytest.raises(ValueError):
        m.scores[0] = 1.0  # read-only view


def test_observation_has_no_nan_and_right_flags():
    rng = np.random.default_rng(2)
    dense = ScoreMap.from_coarse(_scout(rng), 8)
    dense.set_outcome(5, Outcome.ACQUIRED)
    dense.set_scores([5], [1000.0])
    obs = dense.observation()
    assert tuple(obs) == OBSERVATION_MAP_KEYS
    for k, a in obs.items():
        assert a.dtype == np.float32 and a.shape == (768,) and np.isfinite(a).all(), k
    assert obs["score"].max() == 1.0 and obs["score"][5] == 1.0 and obs["score"].min() >= 0
    np.testing.assert_array_equal(obs["score"][obs["score_known"] == 0], 0)
    np.testing.assert_array_equal(obs["action_mask"], dense.valid)
    assert obs["attempted"][5] == 1 and obs["acquired"][5] == 1 and obs["action_mask"][5] == 0


# ---- inverse-power distribution -------------------------------------------------------------
def test_paper_weight_ratio():
    x = np.array([118.0, 558.0])
    for s, paper in ((1, 2.11e-1), (5, 4.23e-4), (10, 1.79e-7), (20, 3.20e-14)):
        p = inverse_power_probabilities(x, np.ones(2, bool), s)
        assert p[1] / p[0] == pytest.approx(paper, rel=5e-3)


def test_log_space_stability():
    # 1/x^20 with x = 1e3 is 1e-60 and x = 1e20 would underflow float64 outright
    x = np.array([1e3, 1.1e3, 5e3, 1e20, np.nan])
    p = inverse_power_probabilities(x, np.ones(5, bool), 20)
    assert np.isfinite(p).all() and p.sum() == pytest.approx(1.0)
    assert p[1] / p[0] == pytest.approx(1.1**-20, rel=1e-12)
    assert p[3] == 0 and p[4] == 0
    # the normalised observation scores give the same distribution
    q = inverse_power_probabilities(x / 1e20, np.ones(5, bool), 20)
    np.testing.assert_allclose(p, q, rtol=1e-12, atol=0)


def test_zero_scores_unknown_and_no_valid():
    valid = np.array([True, True, True, False, True])
    x = np.array([0.0, 3.0, 0.0, 0.0, np.nan])
    np.testing.assert_array_equal(inverse_power_probabilities(x, valid, 20), [0.5, 0, 0.5, 0, 0])
    # no valid pixel with a known score: uniform over the valid ones
    y = np.array([np.nan, 2.0, np.nan])
    np.testing.assert_array_equal(inverse_power_probabilities(y, np.array([True, False, True]), 5), [0.5, 0, 0.5])
    with pytest.raises(ValueError, match="no valid pixel"):
        inverse_power_probabilities(y, np.zeros(3, bool), 5)
    with pytest.raises(ValueError, match=">= 0"):
        inverse_power_probabilities(np.array([-1.0]), np.ones(1, bool), 5)


def test_scoremap_weights_exclude_attempted_and_prior_unreachable():
    m = ScoreMap(2)
    m.set_scores(np.arange(m.npix), np.arange(1, m.npix + 1, dtype=float))
    m.set_outcome(0, Outcome.ACQUIRED)
    m._prior_unreachable[1] = True  # as a "zero" transfer would leave it
    w = m.weights(5)
    assert w[0] == 0 and w[1] == 0 and w[2] == w.max()
    np.testing.assert_allclose(w[2:] / w[2], (np.arange(3, m.npix + 1) / 3.0) ** -5.0)
