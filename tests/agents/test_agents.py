"""Agents: the sphere feature extractor, masked choices of every algorithm, large action spaces."""

import gymnasium as gym
import healpy as hp
import numpy as np
import pytest
import torch
from ctgym.agents.features import SphereConvExtractor, neighbour_table

from ctgym.observation import observation_space


def test_neighbour_table_has_no_missing_entries_and_is_symmetric():
    for nside in (1, 2, 4):
        table = neighbour_table(nside)
        npix = hp.nside2npix(nside)
        assert table.shape == (npix, 9) and table.min() >= 0 and table.max() < npix
        assert np.all(table[:, 0] == np.arange(npix))
        # a neighbour's neighbours contain the pixel (HEALPix adjacency is symmetric)
        for p in range(npix):
            for q in table[p, 1:]:
                if q != p:
                    assert p in table[q]


def test_extractor_is_rotation_aware_not_constant():
    space = observation_space(48)
    ext = SphereConvExtractor(space, channels=8)
    torch.manual_seed(0)
    a = {k: torch.zeros((1, *s.shape)) for k, s in space.spaces.items()}
    b = {k: v.clone() for k, v in a.items()}
    b["score"][0, 5] = 1.0
    fa, fb = ext(a), ext(b)
    assert fa.shape == (1, ext.features_dim)
    assert not torch.allclose(fa, fb)


class _Spaces(gym.Env):
    """Only the env's spaces, to build models without simulating (never stepped)."""

    def __init__(self, npix: int, stop: bool = False):
        self.observation_space = observation_space(npix)
        self.action_space = gym.spaces.Discrete(npix + stop)


def _model(algorithm: str, npix: int, stop: bool = False):
    from ctgym.agents.config import load_train_config
    from ctgym.agents.train import build_model
    from stable_baselines3.common.vec_env import DummyVecEnv

    hyper = {"learning_starts": 0} if algorithm == "dqn" else {"n_steps": 8, "batch_size": 8}
    cfg = load_train_config(
        {"algorithm": algorithm, "policy": {"channels": 4, "layers": 1, "net_arch": [8]}, "hyperparameters": hyper}
    )
    return build_model(cfg, DummyVecEnv([lambda: _Spaces(npix, stop)]), None)


def _obs(space, rng, mask):
    obs = {k: rng.uniform(0, 1, s.shape).astype(np.float32) for k, s in space.spaces.items()}
    obs["action_mask"] = mask.astype(np.float32)
    return obs


@pytest.mark.parametrize("algorithm", ["ppo", "dqn"])
def test_ppo_and_dqn_choose_the_masked_argmax_and_load_back(algorithm, tmp_path):
    from ctgym.agents import load

    model = _model(algorithm, 48)
    model.save(tmp_path / "agent.zip")
    agent = load(tmp_path / "agent.zip")
    assert agent.description["algorithm"] == {"ppo": "PPO", "dqn": "DQN"}[algorithm]
    rng = np.random.default_rng(0)
    space = observation_space(48)
    for _ in range(20):
        mask = rng.uniform(size=48) < 0.2
        mask[rng.integers(48)] = True
        obs = _obs(space, rng, mask)
        obs_t, _ = model.policy.obs_to_tensor(obs)
        with torch.no_grad():
            scores = (
                model.q_net(obs_t) if algorithm == "dqn" else model.policy.get_distribution(obs_t).distribution.logits
            )
        expected = int(np.flatnonzero(mask)[np.argmax(scores.numpy()[0][mask])])
        action, _ = agent.predict(obs, deterministic=True)
        assert action == expected and mask[action]
        drawn, _ = agent.predict(obs, deterministic=False)
        assert mask[drawn]
    # a batch (as evaluation passes it) with explicit masks
    masks = np.zeros((3, 48), bool)
    masks[[0, 1, 2], [5, 17, 40]] = True
    batch = {k: np.stack([_obs(space, rng, m)[k] for m in masks]) for k in space.spaces}
    actions, _ = agent.predict(batch, deterministic=False, action_masks=masks)
    assert list(actions) == [5, 17, 40]


@pytest.mark.parametrize("nside", [8, 19])
def test_masked_policy_rolls_a_long_episode_at_large_action_spaces(nside):
    """768 (fast's loop sphere) and 4,332 (the paper's) actions: every choice valid, log-probs finite,
    from all pixels valid down to one, as the mask shrinks over an episode."""
    from ctgym.agents.masked import MaskedAgent

    npix = 12 * nside**2
    model = _model("maskable_ppo", npix)
    agent = MaskedAgent(model)
    ppo_agent = MaskedAgent(_model("ppo", npix))
    space = observation_space(npix)
    rng = np.random.default_rng(nside)
    mask = np.ones(npix, bool)
    steps = 0
    while mask.sum() > 0:
        obs = _obs(space, rng, mask)
        for a in (agent, ppo_agent):
            for deterministic in (False, True):
                action, _ = a.predict(obs, deterministic=deterministic)
                assert mask[action], (steps, action)
        action, _ = agent.predict(obs, deterministic=False)
        obs_t, _ = model.policy.obs_to_tensor(obs)
        _, log_prob, entropy = model.policy.evaluate_actions(obs_t, torch.as_tensor([action]), action_masks=mask[None])
        assert torch.isfinite(log_prob).all() and torch.isfinite(entropy).all() and log_prob.item() <= 0
        # the episode attempts the chosen pixel and loses others to unreachability
        mask[action] = False
        valid = np.flatnonzero(mask)
        mask[rng.choice(valid, size=min(len(valid), npix // 60), replace=False)] = False
        steps += 1
    assert steps >= 50


def test_the_shipped_agent_loads_and_chooses_valid_pixels_of_fast():
    """``agents/pretrained/maskable_ppo_fast.zip`` (its model card in docs/agents.md) still loads with this
    code and picks a valid pixel of fast's 768-pixel sphere under any mask, deterministically."""
    from pathlib import Path

    from ctgym.agents import load

    agent = load(Path(__file__).parents[2] / "agents" / "pretrained" / "maskable_ppo_fast.zip")
    assert agent.description["algorithm"] == "MaskablePPO" and agent.description["num_timesteps"] == 6144
    space = observation_space(768)
    rng = np.random.default_rng(0)
    for _ in range(10):
        mask = rng.uniform(size=768) < 0.3
        obs = _obs(space, rng, mask)
        action, _ = agent.predict(obs, deterministic=True)
        again, _ = agent.predict(obs, deterministic=True)
        assert mask[action] and action == again


@pytest.mark.parametrize("algorithm", ["maskable_ppo", "ppo", "dqn"])
def test_an_agent_plays_the_actions_it_was_trained_with_and_a_stop_mismatch_is_refused(algorithm, tmp_path):
    """Saved without the stop action: fits an env without it, never stops. Saved with it: the
    observation's pixel mask gets the stop appended, it can play it, and an env without it (or,
    the other way round, with it) is refused by the space check, which names the difference."""
    from ctgym.agents import load
    from ctgym.agents.masked import check_agent_spaces, space_overrides

    from ctgym.config import load_config
    from ctgym.errors import ConfigError

    plain_cfg = load_config("tiny")  # 48 pixels
    stop_cfg = load_config("tiny", {"env.stop_action": True})
    rng = np.random.default_rng(0)
    mask = rng.uniform(size=48) < 0.5
    obs = _obs(observation_space(48), rng, mask)
    for stop in (False, True):
        path = tmp_path / f"agent-{stop}.zip"
        model = _model(algorithm, 48, stop=stop)
        model.save(path)
        assert space_overrides(path)["env.stop_action"] is stop
        check_agent_spaces(path, stop_cfg if stop else plain_cfg)  # fits the env it was trained for
        wrong = plain_cfg if stop else stop_cfg
        with_stop, without = (
            "48 pixels (loop_nside 2) and the stop action (env.stop_action: true)",
            "48 pixels (loop_nside 2), no stop action",
        )
        mine, theirs = (with_stop, without) if stop else (without, with_stop)
        with pytest.raises(ConfigError, match="does not fit the env") as err:
            check_agent_spaces(path, wrong)
        assert f"it chooses among {mine} where config 'tiny' has {theirs}" in str(err.value)
        agent = load(path)
        assert agent.stop is stop
        for deterministic in (False, True):
            action, _ = agent.predict(obs, deterministic=deterministic)
            assert (action < 48 and mask[action]) or (stop and action == 48)
        if stop:  # make the stop the agent's best action: it plays it
            net = agent.model.q_net.q_net[-1] if algorithm == "dqn" else agent.model.policy.action_net
            with torch.no_grad():
                net.bias[48] = 1e3
            assert agent.predict(obs, deterministic=True)[0] == 48
