"""``env.stop_action``: one more action, always valid, that ends the scan with what was acquired,
exactly as the budget does; and ``env.image_cost``, the reward's charge per image."""

import gymnasium as gym
import numpy as np
import pytest

import ctgym  # noqa: F401  (registers ctgym/RoboticCT-v0)
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.sphere import Outcome

LOOP_IMAGES = 3  # loop images before the stop


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A measurement data set the module's envs share (the scout scan and images are served, the
    episodes unchanged), so each env does not scan again."""
    return str(tmp_path_factory.mktemp("store"))


def _env(micro, store, **keywords) -> RoboticCTEnv:
    return RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro, measurement_store=store, **keywords)


def _first_valid_pixel(env) -> int:
    return int(np.flatnonzero(env.action_masks()[: env.session.dense.npix])[0])


def _play(env, images: int | None, *, stop: bool):
    """Reset, then the first valid pixel each step until ``images`` loop images were acquired
    (``None``: to the episode's end), then the stop action if ``stop``: ``(actions, steps)``
    with ``steps`` the ``(reward, terminated, truncated, info)`` of every step, and every mask
    checked to end in a True stop action on the way."""
    _, info = env.reset(seed=0)
    scout = env.session.n_acquired
    actions, steps = [], []
    done = False
    while not done and (images is None or env.session.n_acquired < scout + images):
        assert not stop or (env.action_masks()[-1] and info["action_mask"][-1])
        actions.append(_first_valid_pixel(env))
        _, reward, terminated, truncated, info = env.step(actions[-1])
        steps.append((reward, terminated, truncated, info))
        done = terminated or truncated
    if stop:
        assert not done and env.action_masks()[-1]
        actions.append(env.action_space.n - 1)
        _, reward, terminated, truncated, info = env.step(actions[-1])
        steps.append((reward, terminated, truncated, info))
    return actions, steps


def test_the_spaces_have_one_more_action_and_the_same_observation(micro):
    plain = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro)
    made = gym.make("ctgym/RoboticCT-v0", config="tiny", sample="paper-1", overrides=micro, stop_action=True)
    npix = 12 * plain.config.sphere.loop_nside**2
    assert plain.action_space == gym.spaces.Discrete(npix)
    assert made.action_space == gym.spaces.Discrete(npix + 1)
    assert made.observation_space == plain.observation_space
    assert made.unwrapped.config.env.stop_action and not plain.config.env.stop_action


def test_the_stop_action_ends_the_scan_with_the_figures_of_what_was_acquired(micro, store):
    env = _env({**micro, "acquisition.budget": 40}, store, stop_action=True)
    _, steps = _play(env, LOOP_IMAGES, stop=True)
    reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated and info["stopped"]
    assert not any(s[3]["stopped"] for s in steps[:-1])
    assert "pixel" not in info and "outcome" not in info
    n = env.session.n_acquired
    assert n < env.config.acquisition.budget and env.session.n_pending == 0
    assert (
        info["n_acquired"] == n
        and sum(r.phase == "loop" and r.outcome == Outcome.ACQUIRED for r in env.session.records) == LOOP_IMAGES
    )
    stopped_final = env.session.evaluate_final(with_ssim=False).metrics
    # independently: the same poses with the budget set to that image count, ended by the budget
    same = _env({**micro, "acquisition.budget": n}, store)
    _, budget_steps = _play(same, None, stop=False)
    assert budget_steps[-1][1] and same.session.n_acquired == n
    assert [r.pixel for r in same.session.records] == [r.pixel for r in env.session.records]
    assert info["quality_ref"] == pytest.approx(budget_steps[-1][3]["quality_ref"], abs=1e-12)
    budget_final = same.session.evaluate_final(with_ssim=False).metrics
    for name in ("quality_ref", "rmse_ref", "quality", "rmse"):
        assert stopped_final[name] == pytest.approx(budget_final[name], abs=1e-9), name
    # the quality terms telescope to the loop figure at the stop, as they do at the budget
    quality = sum(s[3]["reward_terms"].get("quality", 0.0) for s in steps)
    assert quality == pytest.approx(info["quality_ref"], abs=1e-9)
    assert reward == pytest.approx(sum(info["reward_terms"].values()), abs=1e-12) and reward == 0.0


def test_stopping_before_any_loop_image_keeps_the_scout_and_pays_its_figure(micro, store):
    env = _env(micro, store, stop_action=True, reward="final")
    _, reset_info = env.reset(seed=0)
    assert env.action_masks()[-1] and env.action_masks().shape == (env.action_space.n,)
    scout = env.session.n_acquired
    _, reward, terminated, _, info = env.step(env.action_space.n - 1)
    assert terminated and info["stopped"] and env.session.n_acquired == scout
    assert info["quality_ref"] == pytest.approx(reset_info["quality_ref"], abs=1e-12)  # the scout's loop figure
    assert info["reward_terms"]["final"] == pytest.approx(env.final_quality(), abs=1e-9) == pytest.approx(reward)


def test_a_stop_between_updates_updates_what_is_pending(micro, store):
    env = _env(micro, store, stop_action=True, update_every=5)
    _, steps = _play(env, 2, stop=True)
    info = steps[-1][3]
    assert env.session.n_pending == 0 and "quality_ref" in info and "quality" in info["reward_terms"]
    assert not any("quality_ref" in s[3] for s in steps[:-1])  # 2 images: no update before the stop
    assert info["reward_terms"]["quality"] == pytest.approx(info["quality_ref"], abs=1e-12)


def test_the_exposure_cost_is_the_image_count_times_the_cost(micro, store):
    cost = 0.125
    env = _env(micro, store, image_cost=cost)
    _, steps = _play(env, None, stop=False)
    loop = [r for r in env.session.records if r.phase == "loop"]
    images = sum(r.exposure_s > 0 for r in loop)
    assert images == sum(r.outcome == Outcome.ACQUIRED for r in loop) > 0  # tiny has no calibration to fail
    assert len(loop) > images  # some poses were unreachable: no image, no charge
    exposure = [s[3]["reward_terms"]["exposure"] for s in steps]
    assert sum(exposure) == pytest.approx(-cost * images, abs=1e-12)
    for record, (reward, _, _, info) in zip(loop, steps, strict=True):
        assert info["reward_terms"]["exposure"] == (-cost if record.exposure_s > 0 else 0.0)
        assert reward == pytest.approx(sum(info["reward_terms"].values()), abs=1e-12)
    plain = _env(micro, store)
    _, plain_steps = _play(plain, 1, stop=False)
    assert not any("exposure" in s[3]["reward_terms"] for s in plain_steps)  # no cost, no term
