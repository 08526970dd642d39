"""Shared settings of the agent tests: the tiny scale made cheaper still."""

import pytest


def _train_config(micro: dict, **changes) -> dict:
    """A training config on MICRO tiny: train on paper-1, validate on one validation sample."""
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


@pytest.fixture
def micro_train_config(micro):
    """A training config on MICRO tiny (``_train_config``); keyword arguments replace its keys."""

    def make(**changes):
        return _train_config(micro, **changes)

    return make


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory, micro_session):
    """A finished ``ctgym train`` folder of the MICRO config (16 steps, validations and checkpoints
    at 8 and 16), trained once per session: copy it before changing anything in it."""
    from ctgym.agents import train

    out = tmp_path_factory.mktemp("micro_run") / "run"
    train(_train_config(micro_session), out, progress=False)
    return out
