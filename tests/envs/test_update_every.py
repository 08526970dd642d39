"""``env.update_every``: the loop's update every K acquisitions and at the episode's end, the
reward terms then, and nothing else changed."""

import itertools

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.errors import ConfigError


def _episode(micro, update_every: int, streak_weight: float = 0.0):
    """A MICRO tiny paper-1 episode, the first valid pixel each step: ``(env, [(reward, info, obs)])``."""
    env = RoboticCTEnv(
        config="tiny", sample="paper-1", overrides=micro, update_every=update_every, streak_weight=streak_weight
    )
    env.reset(seed=0)
    steps, done = [], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(np.flatnonzero(env.action_masks())[0]))
        steps.append((reward, info, obs))
        done = terminated or truncated
    return env, steps


@pytest.mark.parametrize("k", [2, 3])
def test_updates_come_every_k_acquisitions_and_at_the_end(micro, k):
    env, steps = _episode(micro, k, streak_weight=1.0)
    acquired_since, expected = 0, []
    for i, (_, info, _) in enumerate(steps):
        acquired_since += info["outcome"] == "acquired"
        updates = acquired_since >= k or (i == len(steps) - 1 and acquired_since > 0)
        expected.append(updates)
        if updates:
            acquired_since = 0
    updated = ["quality_ref" in info for _, info, _ in steps]
    assert updated == expected
    assert any(updated) and not all(updated)
    for updates, (_, info, _) in zip(updated, steps, strict=True):
        assert ("quality" in info["reward_terms"]) == updates
        assert ("streak" in info["reward_terms"]) == (updates and "streak" in steps[-1][1]["reward_terms"])
    assert env.session.n_pending == 0


def test_the_terms_sum_to_the_last_update_and_the_scores_wait_for_it(micro):
    _, steps = _episode(micro, 3)
    quality_terms = [info["reward_terms"].get("quality", 0.0) for _, info, _ in steps]
    # the first update's gain starts from 0, so the terms telescope to the last update's figure
    assert sum(quality_terms) == pytest.approx(steps[-1][1]["quality_ref"], abs=1e-9)
    for (_, _, prev), (_, info, obs) in itertools.pairwise(steps):
        if "quality_ref" not in info and info["outcome"] == "acquired":
            assert np.array_equal(obs["score"], prev["score"])  # no re-scoring between updates
            assert obs["attempted"].sum() == prev["attempted"].sum() + 1


def test_k_changes_the_loop_not_the_pool(micro):
    """The poses are the actions': K changes the loop reconstruction, not the images acquired, so
    the final reconstruction (of the whole pool) is the same for every K."""
    env1, steps1 = _episode(micro, 1)
    env4, steps4 = _episode(micro, 4)
    assert [i["pixel"] for _, i, _ in steps1] == [i["pixel"] for _, i, _ in steps4]
    assert env1.session.n_acquired == env4.session.n_acquired
    assert env1.final_quality() == pytest.approx(env4.final_quality(), abs=1e-6)
    assert steps1[-1][1]["quality_ref"] != pytest.approx(steps4[-1][1]["quality_ref"], abs=1e-6)


def test_update_every_is_range_checked_and_refused_with_the_absorption_reward():
    with pytest.raises(ConfigError, match="update_every"):
        load_config("tiny", {"env.update_every": 0})
    with pytest.raises(ConfigError, match=r"absorption.*update_every 1"):
        load_config("tiny", {"env.update_every": 2, "env.reward": "absorption"})
