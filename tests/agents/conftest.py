"""Shared settings of the agent tests: the tiny scale made cheaper still."""

import pytest


@pytest.fixture
def micro_train_config(micro):
    """A training config on MICRO tiny: train on paper-1, validate on one validation sample."""

    def make(**changes):
        cfg = {
            "name": "test",
            "env": {
                "config": "tiny",
                "overrides": dict(micro),
                "train_samples": "paper-1",
                "val_samples": "random:val",
            },
            "algorithm": "maskable_ppo",
            "total_timesteps": 16,
            "n_envs": 1,
            "vec_env": "dummy",
            "seed": 0,
            "policy": {"channels": 8, "layers": 1, "net_arch": [16]},
            "hyperparameters": {"n_steps": 8, "batch_size": 8, "n_epochs": 2},
            "eval": {"freq": 8, "episodes": 1},
            "checkpoint": {"freq": 8},
        }
        for key, value in changes.items():
            cfg[key] = {**cfg[key], **value} if isinstance(value, dict) and isinstance(cfg.get(key), dict) else value
        return cfg

    return make
