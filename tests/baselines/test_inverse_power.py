"""The inverse-power sampler draws from w_i / sum w and never from a weight-0 pixel."""

from __future__ import annotations

import numpy as np
import pytest
from ctgym.baselines import InversePowerSampler
from scipy import stats

from ctgym.sphere import Outcome, ScoreMap


def _observation(m: ScoreMap) -> dict[str, np.ndarray]:
    obs = m.observation()
    obs["budget_used"] = np.zeros(1, np.float32)
    obs["time_used"] = np.zeros(1, np.float32)
    return obs


def test_empirical_frequencies_match_weights():
    m = ScoreMap(1)  # 12 pixels
    scores = np.array([100, 110, 120, 150, 200, 105, 90, 300, 130, 100, 115, 125], float)
    m.set_scores(np.arange(12), scores)
    m.set_outcome(6, Outcome.ACQUIRED)  # the best score, but attempted
    m.set_outcome(0, Outcome.UNREACHABLE)
    m._prior_unreachable[9] = True  # as a "zero" transfer leaves it
    obs = _observation(m)
    obs["score_known"][11] = 0  # pixel 11: valid but no score -> weight 0
    obs["score"][11] = 0
    sampler = InversePowerSampler(s=5, rng=12345)
    valid = obs["action_mask"] > 0.5
    p = sampler.weights(np.where(obs["score_known"] > 0, obs["score"], np.nan), valid)
    expected = np.where(valid & (np.arange(12) != 11), scores**-5.0, 0)
    np.testing.assert_allclose(p, expected / expected.sum(), rtol=1e-5)  # float32 observation scores

    n_envs, n_calls = 1000, 20
    batch = {k: np.repeat(v[None], n_envs, axis=0) for k, v in obs.items()}
    draws = np.concatenate([sampler.predict(batch)[0] for _ in range(n_calls)])
    counts = np.bincount(draws, minlength=12)
    assert counts[p == 0].sum() == 0  # attempted, unreachable, unknown: never drawn
    pos = p > 0
    chi2 = ((counts[pos] - draws.size * p[pos]) ** 2 / (draws.size * p[pos])).sum()
    assert stats.chi2.sf(chi2, pos.sum() - 1) > 1e-3
    # the test has power: frequencies from s = 4 instead of 5 are rejected
    wrong = np.where(pos, scores**-4.0, 0)
    wrong /= wrong.sum()
    chi2_wrong = ((counts[pos] - draws.size * wrong[pos]) ** 2 / (draws.size * wrong[pos])).sum()
    assert stats.chi2.sf(chi2_wrong, pos.sum() - 1) < 1e-6


def test_s20_paper_scores_and_large_scores_draw_sensibly():
    m = ScoreMap(1)
    m.set_scores(np.arange(12), np.r_[118.0, np.full(11, 558.0)])
    draws = np.concatenate(
        [
            InversePowerSampler(s=20, rng=s).predict(
                {k: np.repeat(v[None], 50, 0) for k, v in _observation(m).items()}
            )[0]
            for s in range(4)
        ]
    )
    assert np.all(draws == 0)  # 11 * 3.2e-14 of the mass elsewhere
    m2 = ScoreMap(1)
    m2.set_scores(np.arange(12), 1e3 + np.arange(12.0))
    p = InversePowerSampler(s=20).weights(m2.scores, m2.valid)
    assert np.isfinite(p).all() and p.sum() == pytest.approx(1) and np.all(np.diff(p) < 0)


def test_zero_scores_draw_uniformly_among_zeros():
    m = ScoreMap(1)
    m.set_scores(np.arange(12), [0, 5, 0, 0, 1, 1, 1, 1, 1, 1, 1, 0])
    m.set_outcome(11, Outcome.ACQUIRED)
    obs = _observation(m)
    batch = {k: np.repeat(v[None], 3000, 0) for k, v in obs.items()}
    counts = np.bincount(InversePowerSampler(s=20, rng=0).predict(batch)[0], minlength=12)
    assert set(np.flatnonzero(counts)) == {0, 2, 3}
    assert counts[[0, 2, 3]].min() > 900  # 1000 each expected; binomial sd about 26


def test_unknown_everywhere_draws_uniformly_among_valid():
    m = ScoreMap(1)
    m.set_outcome(4, Outcome.UNREACHABLE)
    batch = {k: np.repeat(v[None], 2200, 0) for k, v in _observation(m).items()}
    counts = np.bincount(InversePowerSampler(rng=1).predict(batch)[0], minlength=12)
    assert counts[4] == 0 and counts[np.arange(12) != 4].min() > 130  # 200 each expected, sd 13.5


def test_constructor_checks():
    assert InversePowerSampler().r_deg == 5.0 and InversePowerSampler().s == 20.0
    with pytest.raises(ValueError, match="s must"):
        InversePowerSampler(s=-1)
    with pytest.raises(ValueError, match="r_deg"):
        InversePowerSampler(r_deg=float("nan"))
    with pytest.raises(TypeError, match="rng"):
        InversePowerSampler(rng="seed")


def test_paper_sample_1_scout_scores_steer_the_sampler_off_the_plate_normal():
    """Scout scores of paper sample 1 (ground-truth segmentation, L0 per coarse direction),
    transferred to the dense sphere: with s = 20 the draws avoid looking at the plate head-on."""
    import torch

    from ctgym.config import load_config
    from ctgym.ct.score import l0_scores
    from ctgym.ct.segment import segment
    from ctgym.geometry import VolumeGeometry, rotation_from_direction
    from ctgym.samples import get_sample, mu_per_mm

    sample = get_sample("paper-1")
    vg = VolumeGeometry.cube(32, 100.0)
    table = np.array([0.0 if m == "air" else float(mu_per_mm(m, 45.0)) for m in sample.materials], np.float32)
    seg = segment(torch.from_numpy(table[sample.labels(vg)]), sample, vg)
    coarse = ScoreMap(3)
    dirs = coarse.directions()
    scanner = load_config("fast").scanner.setup()
    geom = scanner.geometry(np.stack([rotation_from_direction(d) for d in dirs]), np.zeros((coarse.npix, 3)))
    scores = l0_scores(seg, vg, geom)
    for p in range(coarse.npix):
        coarse.set_outcome(p, Outcome.ACQUIRED)
    coarse.set_scores(np.arange(coarse.npix), scores)
    # the plate's normal is x: the coarse scores fall with |d_x|
    assert np.corrcoef(np.abs(dirs[:, 0]), scores)[0, 1] > 0.8

    dense = ScoreMap.from_coarse(coarse, 8)
    sampler = InversePowerSampler(r_deg=10, s=20, rng=3)
    picked = []
    for _ in range(40):
        a, _ = sampler.predict(_observation(dense))
        x = float(scores[coarse.pixel_of(dense.direction(a))])  # a stand-in for the new measurement
        dense.set_outcome(a, Outcome.ACQUIRED)
        dense.set_scores([a], [x])
        dense.disc_update(a, x, np.radians(sampler.r_deg))
        picked.append(a)
    # uniform directions have mean |d_x| = 0.5; the sampler keeps well away from head-on
    assert np.abs(dense.direction(picked)[:, 0]).mean() < 0.3
