"""Training and evaluation of SB3 agents on ``ctgym/RoboticCT-v0``.

``train`` builds (vectorised) environments, a ``MaskablePPO`` (sb3-contrib; invalid pixels
are masked out of the policy's distribution) with the sphere-convolution features extractor,
and learns. ``MaskedAgent`` wraps a trained model in the policy interface every baseline
answers, reading the mask from the observation, so the benchmark runs agents and baselines
alike.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from ctgym.agents.features import SphereConvExtractor

__all__ = ["MaskedAgent", "make_env_fn", "make_vec_env", "train"]


def make_env_fn(
    config="fast", sample="random", seed: int = 0, torch_threads: int | None = None, **env_kwargs: Any
) -> Callable[[], gym.Env]:
    """A picklable factory of one ``ctgym/RoboticCT-v0`` (for ``SubprocVecEnv``).

    ``torch_threads``: set the torch CPU threads of the process that builds the env (a
    subprocess worker); None leaves them.
    """

    def _make() -> gym.Env:
        import ctgym  # noqa: F401  (registers the id in the subprocess)

        if torch_threads is not None:
            import torch

            torch.set_num_threads(torch_threads)

        env = gym.make("ctgym/RoboticCT-v0", config=config, sample=sample, **env_kwargs)
        env.reset(seed=seed)
        return env

    return _make


def make_vec_env(
    n_envs: int = 1,
    *,
    subprocess: bool = False,
    config="fast",
    sample="random",
    seed: int = 0,
    torch_threads: int | None = None,
    **env_kwargs: Any,
):
    """``n_envs`` environments seeded ``seed, seed+1, ...`` in a Dummy- or SubprocVecEnv.

    Subprocess workers share the machine's cores: each gets ``torch_threads`` torch threads,
    by default ``cores // n_envs`` (at least 1), since every worker starting a thread per core
    oversubscribes the machine and runs several times slower.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if subprocess and torch_threads is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        torch_threads = max(1, cores // n_envs)
    fns = [
        make_env_fn(config, sample, seed + i, torch_threads if subprocess else None, **env_kwargs)
        for i in range(n_envs)
    ]
    return SubprocVecEnv(fns, start_method="spawn") if subprocess else DummyVecEnv(fns)


def train(
    *,
    config="fast",
    sample="random",
    total_timesteps: int = 10_000,
    n_envs: int = 1,
    subprocess: bool = False,
    seed: int = 0,
    n_steps: int = 128,
    batch_size: int = 64,
    channels: int = 32,
    out: Path | None = None,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    **env_kwargs: Any,
):
    """Train a ``MaskablePPO`` agent; save it to ``out`` (a ``.zip``) if given. Returns the model."""
    from sb3_contrib import MaskablePPO

    vec = make_vec_env(n_envs, subprocess=subprocess, config=config, sample=sample, seed=seed, **env_kwargs)
    model = MaskablePPO(
        "MultiInputPolicy",
        vec,
        n_steps=n_steps,
        batch_size=batch_size,
        seed=seed,
        verbose=verbose,
        tensorboard_log=tensorboard_log,
        policy_kwargs={
            "features_extractor_class": SphereConvExtractor,
            "features_extractor_kwargs": {"channels": channels},
        },
    )
    model.learn(total_timesteps=total_timesteps)
    if out is not None:
        model.save(str(out))
    vec.close()
    return model


class MaskedAgent:
    """A trained SB3 model behind the baselines' ``predict`` interface, masks from the observation."""

    def __init__(self, model):
        self.model = model

    @classmethod
    def load(cls, path: str | Path) -> MaskedAgent:
        from sb3_contrib import MaskablePPO

        return cls(MaskablePPO.load(str(path), device="cpu"))

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        masks = np.asarray(observation["action_mask"]) > 0.5
        return self.model.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic, action_masks=masks
        )
