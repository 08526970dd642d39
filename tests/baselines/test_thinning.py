"""Tours below their length: the whole sphere and the circle thinned evenly, never cut short."""

from __future__ import annotations

import numpy as np
import pytest
from ctgym.baselines import Circular, WholeSphere
from ctgym.baselines.base import evenly_spaced

from ctgym.sphere import Outcome, ScoreMap


def _episode(policy, m: ScoreMap, budget: int, rng=None, fail: float = 0.0) -> list[int]:
    """Play until ``budget`` pixels are acquired; a fraction ``fail`` of attempts fails."""
    acquired = []
    while m.acquired.sum() < budget:
        a, _ = policy.predict(m.observation())
        if rng is not None and rng.random() < fail:
            m.set_outcome(a, Outcome.HARDWARE_FAILURE)
        else:
            m.set_outcome(a, Outcome.ACQUIRED)
            acquired.append(a)
    return acquired


def _octants(d: np.ndarray) -> np.ndarray:
    return np.bincount((d[:, 0] > 0) * 4 + (d[:, 1] > 0) * 2 + (d[:, 2] > 0), minlength=8)


def test_evenly_spaced():
    np.testing.assert_array_equal(evenly_spaced(10, 5), [1, 3, 5, 7, 9])
    np.testing.assert_array_equal(evenly_spaced(4, 9), [0, 1, 2, 3])
    idx = evenly_spaced(972, 100)
    assert idx.size == 100 and np.unique(idx).size == 100 and np.all(np.diff(idx) >= 9)


@pytest.mark.parametrize("fail", [0.0, 0.2])
def test_whole_sphere_below_its_tour_spreads_over_the_sphere(fail):
    m = ScoreMap(19)
    budget = 120  # of the tour's 972
    played = _episode(WholeSphere(nside=9, budget=budget), m, budget, np.random.default_rng(1), fail)
    d = m.direction(played)
    assert len(played) == budget
    north = int((d[:, 2] > 0).sum())
    assert abs(north - (budget - north)) <= 0.1 * budget  # hemispheres balanced
    octants = _octants(d)
    assert octants.min() >= budget / 8 * 0.6 and octants.max() <= budget / 8 * 1.4
    # the first 120 of the serpentine are all in the north cap: what the thinning must avoid
    cut = m.direction(WholeSphere(nside=9).tour(19)[:budget])
    assert (cut[:, 2] > 0.5).all()


def test_whole_sphere_thinning_respects_masks_and_the_scout():
    m = ScoreMap(8)
    rng = np.random.default_rng(2)
    for p in rng.choice(m.npix, 150, replace=False):  # the scout's images and its unreachable pixels
        m.set_outcome(int(p), Outcome.ACQUIRED if rng.random() < 0.7 else Outcome.UNREACHABLE)
    scout = int(m.acquired.sum())
    policy = WholeSphere(nside=4, budget=scout + 60)
    played = _episode(policy, m, scout + 60)
    assert len(played) == 60 and len(set(played)) == 60
    d = m.direction(played)
    assert abs(int((d[:, 2] > 0).sum()) - 30) <= 6
    assert set(played) <= set(policy.tour(8).tolist())


def test_circle_below_its_length_spreads_along_it():
    m = ScoreMap(19)
    budget = 19  # of the circle's 76 views
    played = _episode(Circular(budget=budget), m, budget)
    az = np.sort(np.mod(np.arctan2(*m.direction(played)[:, 1::-1].T), 2 * np.pi))
    gaps = np.diff(np.concatenate([az, az[:1] + 2 * np.pi]))
    np.testing.assert_allclose(gaps, 2 * np.pi / budget, atol=1e-9)


def test_thinned_tour_starts_over_on_a_new_episode():
    policy = WholeSphere(nside=9, budget=50)
    first = _episode(policy, ScoreMap(19), 50)
    again = _episode(policy, ScoreMap(19), 50)
    assert first == again


def test_params_describe_the_policy():
    assert WholeSphere(nside=4, budget=30).params() == {"nside": 4, "budget": 30}
    assert Circular(n_views=10, tilt_deg=5).params() == {"n_views": 10, "tilt_deg": 5.0, "budget": None}
    with pytest.raises(ValueError, match="budget"):
        WholeSphere(budget=0)
