"""The acquisition session: scout scan, loop step, time accounting, seeding, cache."""

import healpy as hp
import numpy as np
import pytest
import torch

from ctgym.acquisition import AcquisitionSession
from ctgym.config import load_config
from ctgym.robot import RobotCell
from ctgym.samples import get_sample
from ctgym.sphere import Outcome

CFG = load_config("tiny")


@pytest.fixture(scope="module")
def robot():
    return RobotCell(CFG)


@pytest.fixture(scope="module")
def sample():
    return get_sample("paper-1")


def _session(robot, sample, seed=0, cache=None, cfg=CFG):
    s = AcquisitionSession(cfg, sample, np.random.default_rng(seed), robot=robot, measurement_cache=cache)
    s.scout()
    return s


def test_scout_attempts_every_coarse_pixel_and_initialises_the_dense_map(robot, sample):
    s = _session(robot, sample)
    assert len(s.records) == s.coarse.npix == 12
    assert all(r.phase == "scout" for r in s.records)
    acquired = [r for r in s.records if r.outcome == Outcome.ACQUIRED]
    assert len(acquired) == s.n_acquired > 0
    assert all(r.score is not None and r.score >= 0 for r in acquired)
    assert s.volume is not None and s.volume.shape == CFG.recon.loop_geometry().shape
    assert s.dense.npix == 48
    for r in s.records:
        assert s.dense.attempted[r.dense_pixel]


def test_step_rescores_and_updates_the_disc(robot, sample):
    s = _session(robot, sample, seed=1)
    valid = np.flatnonzero(~s.dense.attempted & ~s.dense.prior_unreachable)
    for pix in valid:
        result = s.step(int(pix))
        if result.outcome == Outcome.ACQUIRED:
            break
    assert result.outcome == Outcome.ACQUIRED and result.quality is not None
    rec = result.record
    assert s.dense.scores[pix] == rec.score
    disc = hp.query_disc(s.dense.nside, s.dense.direction(int(pix)), np.radians(CFG.sphere.r_deg), inclusive=False)
    free = [int(p) for p in disc if not s.dense.attempted[p]]
    assert free and all(s.dense.scores[p] == rec.score for p in free)
    with pytest.raises(ValueError, match="already attempted"):
        s.step(int(pix))
    with pytest.raises(ValueError, match="outside the dense sphere"):
        s.step(48)


def test_rescoring_through_the_solvers_projectors_gives_the_planned_scores(robot, sample):
    """The re-scoring projects the segmentation with the loop solver's projectors (planned
    once, as the pool grew); the scores are those of a fresh plan of the pool's geometries."""
    from ctgym.ct.score import l0_scores

    s = _session(robot, sample, seed=2)
    for pix in np.flatnonzero(~s.dense.attempted & ~s.dense.prior_unreachable)[:6]:
        s.step(int(pix))
    _, _, geom = s.pool.stack("loop")
    planned = l0_scores(s.segmentation.volume, s.loop_vol, geom)
    recorded = [r.score for r in s.records if r.pool_index is not None]
    assert planned.max() > 0 and len(recorded) == s.n_acquired == geom.n_views
    assert np.array_equal(planned, np.array(recorded))


def test_an_empty_segmentation_scores_every_pose_zero_without_projecting(robot, sample, monkeypatch):
    """Where nothing in the loop reconstruction passes the threshold every pose's L0 score is 0,
    and the re-scoring does not project the empty volume through the solver's projectors."""
    import dataclasses

    import ctgym.acquisition as acquisition

    s = _session(robot, sample, seed=3)
    real = acquisition.segment
    monkeypatch.setattr(
        acquisition,
        "segment",
        lambda *a, **k: dataclasses.replace(seg := real(*a, **k), volume=torch.zeros_like(seg.volume)),
    )
    monkeypatch.setattr(s._recon, "project", lambda *_: pytest.fail("projected an empty segmentation"))
    for pix in np.flatnonzero(~s.dense.attempted & ~s.dense.prior_unreachable)[:3]:
        s.step(int(pix))
    scores = [r.score for r in s.records if r.pool_index is not None]
    assert len(scores) == s.n_acquired and scores == [0.0] * len(scores)


def test_a_restored_scout_reuses_the_projectors_of_the_last_restore_and_changes_nothing(robot, sample):
    from ctgym.acquisition import SCOUT_PROJECTORS

    cache: dict = {}
    _session(robot, sample, cache=cache)  # the live scan, stored
    SCOUT_PROJECTORS.clear()
    first = _session(robot, sample, cache=cache)  # restored: plans and keeps the projectors
    second = _session(robot, sample, cache=cache)  # restored: reuses them
    assert first.scout_replayed and second.scout_replayed
    ops = second._recon.projectors()
    assert ops and all(a is b for a, b in zip(ops, first._recon.projectors(), strict=True))
    SCOUT_PROJECTORS.clear()
    fresh = _session(robot, sample, cache=cache)  # restored with projectors planned anew
    assert not any(a is b for a, b in zip(ops, fresh._recon.projectors(), strict=True))
    pixels = np.flatnonzero(~second.dense.attempted & ~second.dense.prior_unreachable)[:4]
    for s in (second, fresh):
        for pix in pixels:
            s.step(int(pix))
    assert torch.equal(second.volume, fresh.volume)
    assert [r.score for r in second.records] == [r.score for r in fresh.records]


def test_measurement_time_is_moves_plus_exposures(robot, sample):
    s = _session(robot, sample, seed=2)
    expect = sum(r.move_s + r.exposure_s for r in s.records)
    assert s.measurement_time_s == pytest.approx(expect)
    assert all(r.exposure_s == CFG.robot.exposure_s for r in s.records if r.outcome == Outcome.ACQUIRED)


def test_same_seed_same_episode_and_cache_changes_nothing(robot, sample):
    cache: dict = {}
    a = _session(robot, sample, seed=3, cache=cache)
    b = _session(robot, sample, seed=3, cache=cache)  # served from the cache
    c = _session(robot, sample, seed=3)  # no cache
    assert len(cache) > 0
    for other in (b, c):
        assert [(r.pixel, r.outcome, r.score) for r in a.records] == [
            (r.pixel, r.outcome, r.score) for r in other.records
        ]
        assert torch.equal(a.volume, other.volume)


def test_calibration_switch_uses_commanded_geometry(robot, sample):
    cfg = load_config("tiny", {"calibration.enabled": False})
    s = _session(robot, sample, seed=0, cfg=cfg)
    assert s.n_acquired > 0
    assert all(r.reprojection_px is None for r in s.records)
