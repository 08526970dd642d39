"""The pixel head: each pixel's logit from its own sphere features, so a per-pixel rule is learnable."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from ctgym.agents.config import load_train_config
from ctgym.agents.pixel_head import MaskablePixelPolicy, PixelPolicy
from ctgym.agents.train import build_model
from stable_baselines3.common.vec_env import DummyVecEnv

from ctgym.errors import ConfigError
from ctgym.observation import observation_space

NPIX = 48  # Nside 2


class _Spaces(gym.Env):
    """Only the env's spaces, to build models without simulating (never stepped)."""

    def __init__(self, npix: int, stop: bool = False):
        self.observation_space = observation_space(npix)
        self.action_space = gym.spaces.Discrete(npix + stop)


def _model(algorithm: str, head: str, npix: int = NPIX, seed: int = 0, stop: bool = False):
    cfg = load_train_config(
        {
            "algorithm": algorithm,
            "seed": seed,
            "policy": {"channels": 8, "layers": 1, "net_arch": [16], "head": head},
            "hyperparameters": {"n_steps": 8, "batch_size": 8},
        }
    )
    return build_model(cfg, DummyVecEnv([lambda: _Spaces(npix, stop)]), None)


def _greedy_batch(rng, n: int, npix: int = NPIX):
    """Observations with every score known and about half the pixels valid, and the valid pixel
    of lowest score in each: the greedy rule (the sampler's s -> inf limit)."""
    space = observation_space(npix)
    obs = {k: rng.uniform(0, 1, (n, *s.shape)).astype(np.float32) for k, s in space.spaces.items()}
    obs["score_known"][:] = 1.0
    masks = rng.uniform(size=(n, npix)) < 0.5
    masks[np.arange(n), rng.integers(npix, size=n)] = True
    obs["action_mask"] = masks.astype(np.float32)
    best = np.where(masks, obs["score"], np.inf).argmin(axis=1)
    return {k: torch.as_tensor(v) for k, v in obs.items()}, torch.as_tensor(best), masks


def _imitation_accuracy(model, steps: int = 200) -> float:
    """Fit the policy to the greedy rule by maximum likelihood (the masked log-probability of
    ``evaluate_actions``, SB3's own path), then the held-out share of masked argmax choices that
    are the greedy pixel."""
    policy = model.policy
    rng = np.random.default_rng(1)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        obs, best, masks = _greedy_batch(rng, 64)
        _, log_prob, _ = policy.evaluate_actions(obs, best, action_masks=masks)
        opt.zero_grad()
        (-log_prob.mean()).backward()
        opt.step()
    obs, best, masks = _greedy_batch(np.random.default_rng(2), 512)
    with torch.no_grad():
        dist = policy.get_distribution(obs, action_masks=masks)
        chosen = dist.get_actions(deterministic=True)
    return float((chosen == best).float().mean())


def test_pixel_head_learns_the_lowest_score_rule_that_the_pooled_head_cannot():
    """Pooled features keep no pixel's own score, so the pooled head stays at chance (1 in about
    25 valid pixels; 0.03 measured); the pixel head reads it and follows the rule (0.83 measured
    after the same 200 steps)."""
    pixel = _imitation_accuracy(_model("maskable_ppo", "pixel"))
    pooled = _imitation_accuracy(_model("maskable_ppo", "pooled"))
    assert pixel > 0.7, pixel
    assert pooled < 0.1, pooled


@pytest.mark.parametrize(("algorithm", "cls"), [("maskable_ppo", MaskablePixelPolicy), ("ppo", PixelPolicy)])
def test_pixel_policies_save_and_load_back_with_the_same_choices(algorithm, cls, tmp_path):
    from ctgym.agents import load

    model = _model(algorithm, "pixel", seed=3)
    assert isinstance(model.policy, cls)
    # the logits are per pixel: the action net has no weight of size npix
    assert all(NPIX not in p.shape for p in model.policy.action_net.parameters())
    model.save(tmp_path / "agent.zip")
    agent = load(tmp_path / "agent.zip")
    assert agent.description["algorithm"] == {"maskable_ppo": "MaskablePPO", "ppo": "PPO"}[algorithm]
    assert isinstance(agent.model.policy, cls) and agent.model.policy.head_arch == [16]
    obs, _, masks = _greedy_batch(np.random.default_rng(4), 16)
    for i in range(16):
        one = {k: v[i].numpy() for k, v in obs.items()}
        obs_t, _ = model.policy.obs_to_tensor(one)
        with torch.no_grad():
            logits = model.policy.get_distribution(obs_t).distribution.logits.numpy()[0]
        expected = int(np.flatnonzero(masks[i])[np.argmax(logits[masks[i]])])
        action, _ = agent.predict(one, deterministic=True)
        assert action == expected and masks[i][action]


def test_dqn_has_no_pixel_head():
    with pytest.raises(
        ConfigError, match=r"policy\.head = 'pixel' is a policy head of maskable_ppo and ppo, not of dqn"
    ):
        load_train_config({"algorithm": "dqn", "policy": {"head": "pixel"}})


@pytest.mark.parametrize("distance", [False, True])
def test_an_agent_is_run_with_the_observation_it_was_trained_on(distance, tmp_path):
    """``ppo:PATH`` in ``ctgym run`` and the benchmark sets the env's optional observation keys
    from the agent's saved space, so an agent trained with the distance map gets it."""
    from ctgym.agents.masked import MaskedAgent

    from ctgym.policies import parse_policy

    space = observation_space(NPIX, with_distance=distance)
    env = _Spaces(NPIX)
    env.observation_space = space
    cfg = load_train_config({"policy": {"channels": 4, "layers": 1, "net_arch": [8], "head": "pixel"}})
    build_model(cfg, DummyVecEnv([lambda: env]), None).save(tmp_path / "agent.zip")
    spec = parse_policy(f"ppo:{tmp_path / 'agent.zip'}")
    assert spec.overrides() == {"env.coarse_recon_obs": False, "env.distance_obs": distance, "env.stop_action": False}
    assert ("distance" in MaskedAgent.load(tmp_path / "agent.zip").model.observation_space.spaces) == distance


def test_the_shipped_pixel_agent_loads_with_its_distance_map_and_chooses_valid_pixels():
    """``agents/pretrained/maskable_ppo_scout2_pixel.zip`` (its model card in docs/agents.md): the pixel
    head, trained on fast's 768-pixel sphere with the distance map, which ``ppo:PATH`` switches on."""
    from pathlib import Path

    from ctgym.agents import load

    from ctgym.policies import parse_policy

    path = Path(__file__).parents[2] / "agents" / "pretrained" / "maskable_ppo_scout2_pixel.zip"
    agent = load(path)
    assert agent.description["algorithm"] == "MaskablePPO" and agent.description["num_timesteps"] == 8192
    assert isinstance(agent.model.policy, MaskablePixelPolicy)
    overrides = {"env.coarse_recon_obs": False, "env.distance_obs": True, "env.stop_action": False}
    assert parse_policy(f"ppo:{path}").overrides() == overrides
    space = observation_space(768, with_distance=True)
    rng = np.random.default_rng(0)
    for _ in range(10):
        obs = {k: rng.uniform(0, 1, s.shape).astype(np.float32) for k, s in space.spaces.items()}
        mask = rng.uniform(size=768) < 0.3
        obs["action_mask"] = mask.astype(np.float32)
        action, _ = agent.predict(obs, deterministic=True)
        assert mask[action]


@pytest.mark.parametrize("algorithm", ["maskable_ppo", "ppo"])
def test_the_pixel_head_gives_the_stop_action_a_logit_of_the_pooled_features(algorithm, tmp_path):
    """With the stop action the head has ``npix + 1`` logits: the pixels' as without it, the
    stop's last, from the global features only (a pixel's own features do not move it)."""
    from ctgym.agents import load

    model = _model(algorithm, "pixel", stop=True)
    policy = model.policy
    assert policy.action_net.stop_mlp is not None and _model(algorithm, "pixel").policy.action_net.stop_mlp is None
    obs, _, masks = _greedy_batch(np.random.default_rng(0), 4)
    with torch.no_grad():
        features = policy.extract_features(obs)
        logits = policy.action_net(features)
        split = policy.features_extractor.channels * NPIX
        own = features.clone()
        own[:, :split] += 1.0  # every pixel's own features changed, the global ones kept
        moved = policy.action_net(own)
    assert logits.shape == (4, NPIX + 1)
    assert torch.equal(moved[:, NPIX], logits[:, NPIX]) and not torch.allclose(moved[:, :NPIX], logits[:, :NPIX])
    model.save(tmp_path / "agent.zip")
    agent = load(tmp_path / "agent.zip")
    with torch.no_grad():
        assert torch.equal(agent.model.policy.action_net(features), logits)  # the stop's weights saved and loaded
    one = {k: v[0].numpy() for k, v in obs.items()}
    action, _ = agent.predict(one, deterministic=True)
    assert action == NPIX or masks[0][action]
