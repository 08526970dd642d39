"""WholeSphere and Circular: fixed tours, each pixel once, short moves, masks skipped."""

from __future__ import annotations

import healpy as hp
import numpy as np
from ctgym.baselines import Circular, WholeSphere
from ctgym.baselines.whole_sphere import serpentine_rings

from ctgym.sphere import Outcome, ScoreMap


def _angles(dirs: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((dirs[1:] * dirs[:-1]).sum(1), -1, 1))


def _play(policy, m: ScoreMap, steps: int) -> list[int]:
    out = []
    for _ in range(steps):
        a, _ = policy.predict(m.observation())
        m.set_outcome(a, Outcome.ACQUIRED)
        out.append(a)
    return out


def test_serpentine_is_a_permutation_with_short_steps():
    order = serpentine_rings(9)
    np.testing.assert_array_equal(np.sort(order), np.arange(972))
    dirs = np.stack(hp.pix2vec(9, order, nest=False), axis=1)
    # every step stays within about two pixel spacings (rings change at the reversal points)
    assert _angles(dirs).max() < 2.5 * hp.nside2resol(9)


def test_whole_sphere_visits_each_of_its_972_pixels_once():
    policy = WholeSphere(nside=9)
    tour = policy.tour(19)
    assert tour.size == 972  # Nside 9 directions land on distinct Nside 19 pixels
    m = ScoreMap(19)
    played = _play(policy, m, 972)
    np.testing.assert_array_equal(played, tour)
    assert len(set(played)) == 972
    # the mapped pixel is the one nearest its Nside 9 direction
    src = np.stack(hp.pix2vec(9, serpentine_rings(9), nest=False), axis=1)
    err = np.arccos(np.clip((src * m.direction(tour)).sum(1), -1, 1))
    assert err.max() <= hp.max_pixrad(19)
    # short moves: far shorter than a random order of the same pixels (mean about 90 deg)
    assert np.median(_angles(m.direction(tour))) < 1.5 * hp.nside2resol(9)
    # after the tour the policy goes on with the rest, never repeating
    more = _play(policy, m, 20)
    assert not set(more) & set(played)


def test_whole_sphere_skips_masked_and_dedups_on_a_coarser_dense_sphere():
    policy = WholeSphere(nside=9)
    tour = policy.tour(8)  # 972 directions onto 768 pixels: repeats removed
    assert np.unique(tour).size == tour.size and 500 < tour.size <= 768
    m = ScoreMap(8)
    masked = tour[1::3]
    for p in masked:
        m.set_outcome(int(p), Outcome.UNREACHABLE)
    played = _play(policy, m, tour.size - masked.size)
    np.testing.assert_array_equal(played, [p for p in tour if p not in set(masked)])


def test_circular_untilted_is_the_equator_ring_in_order():
    for nside in (8, 19):
        m = ScoreMap(nside)
        policy = Circular()
        played = _play(policy, m, 4 * nside)
        d = m.direction(played)
        np.testing.assert_allclose(d[:, 2], 0, atol=1e-12)  # the equatorial ring
        az = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        np.testing.assert_allclose(np.diff(az), 2 * np.pi / (4 * nside), rtol=1e-9)
        # then the bands next to the equator
        nxt = m.direction(_play(policy, m, 4 * nside))
        assert np.abs(nxt[:, 2]).max() < 2.0 / (3 * nside) + 1e-9


def test_circular_tilted_lies_on_its_great_circle():
    policy = Circular(n_views=90, tilt_deg=40)
    tour = policy.tour(19)
    axis = np.array([np.sin(np.radians(40)), 0, np.cos(np.radians(40))])  # y-rotation of +z
    off_plane = np.arcsin(np.abs(ScoreMap(19).direction(tour) @ axis))
    assert off_plane.max() <= hp.max_pixrad(19)
    assert 60 <= tour.size <= 90
    dirs = policy.directions(19)
    np.testing.assert_allclose(dirs @ axis, 0, atol=1e-12)
