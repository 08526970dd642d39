"""The agent learns: a short MaskablePPO training on tiny moves the policy towards rewarded actions,
and (slow) a longer one beats a random policy on tiny's validation samples."""

import numpy as np
import pytest
import torch
from ctgym.agents import MaskedAgent, train
from ctgym.baselines import make_policy
from stable_baselines3.common.callbacks import BaseCallback

from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.samples import sample_names


class _RolloutProbe(BaseCallback):
    """Keeps the last rollout and the policy's log-probabilities of its actions before the update."""

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        self.obs = {k: torch.as_tensor(v.reshape(-1, *v.shape[2:])) for k, v in buf.observations.items()}
        self.actions = torch.as_tensor(buf.actions.reshape(-1))
        self.masks = buf.action_masks.reshape(len(self.actions), -1)
        self.rewards = buf.rewards.reshape(-1).copy()
        self.log_prob_before = self.log_prob()

    def log_prob(self) -> np.ndarray:
        with torch.no_grad():
            _, lp, _ = self.model.policy.evaluate_actions(self.obs, self.actions, action_masks=self.masks)
        return lp.numpy()


# gamma = 0 and no value loss (the baseline stays at its initial, near-constant output): each
# step's advantage is its own reward, so learning must raise the probability of the actions
# that earned more reward relative to those that earned less.
SIGNAL_STEPS = 32


def test_training_raises_the_probability_of_rewarded_actions(micro_train_config, tmp_path):
    """Fails with learning_rate 0 (nothing moves) and without learn() (no rollout, no update)."""
    probe = _RolloutProbe()
    cfg = micro_train_config(
        total_timesteps=SIGNAL_STEPS,
        hyperparameters={
            "n_steps": SIGNAL_STEPS,
            "batch_size": 16,
            "n_epochs": 10,
            "gamma": 0.0,
            "vf_coef": 0.0,
            "learning_rate": 3e-3,
        },
        eval={"freq": 0},
        checkpoint={"freq": 0},
    )
    model = train(cfg, tmp_path / "run", callbacks=[probe], progress=False)
    assert model.num_timesteps == SIGNAL_STEPS
    assert hasattr(probe, "log_prob_before"), "no rollout was collected: learn() did not run"
    delta = probe.log_prob() - probe.log_prob_before
    r = probe.rewards
    assert r.std() > 0.05  # the rollout holds a reward signal to learn from
    top = r > r.mean() + r.std()
    assert 1 <= top.sum() < len(r) // 2
    # the most rewarded steps' actions gain at least 0.1 nats of log-probability over the others'
    # (0.37 measured at this seed)
    gain = float(delta[top].mean() - delta[~top].mean())
    assert gain > 0.1, gain
    assert np.corrcoef(r, delta)[0, 1] > 0.1


def _episode_return(env, policy, sample: str, seed: int) -> float:
    obs, _ = env.reset(seed=seed, options={"sample": sample})
    total, done = 0.0, False
    while not done:
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, term, trunc, _ = env.step(int(action))
        total += reward
        done = term or trunc
    return total


BEAT_RANDOM_STEPS = 4096
BEAT_RANDOM_MARGIN = 0.005  # quality units (1 - RMSE / RMS(truth)), summed over the episode


@pytest.mark.slow
def test_smoke_training_beats_random_on_validation_samples(micro_train_config, micro, tmp_path):
    """A few thousand MaskablePPO steps on tiny (a pool of 32 training samples) give a higher mean
    return than the random policy on 8 validation samples, same samples and seeds, by the margin."""
    cfg = micro_train_config(
        env={"train_samples": "random:train:0-31", "val_samples": "random:val"},
        total_timesteps=BEAT_RANDOM_STEPS,
        n_envs=2,
        vec_env="subprocess",
        hyperparameters={"n_steps": 64, "batch_size": 64, "n_epochs": 10, "learning_rate": 1e-3, "ent_coef": 0.01},
        eval={"freq": 0},
        checkpoint={"freq": 0},
        policy={"channels": 16, "layers": 2, "net_arch": [32]},
    )
    agent = MaskedAgent(train(cfg, tmp_path / "run", progress=False))
    env = RoboticCTEnv(config="tiny", sample="random:val", overrides=micro, invalid_action="raise")
    names = sample_names("random:val")[:8]
    trained = [_episode_return(env, agent, name, seed) for seed, name in enumerate(names)]
    rand = [_episode_return(env, make_policy("random", rng=seed), name, seed) for seed, name in enumerate(names)]
    assert np.mean(trained) > np.mean(rand) + BEAT_RANDOM_MARGIN, (np.mean(trained), np.mean(rand))
