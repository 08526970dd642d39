"""Stable-Baselines3 agents for ctgym: sphere feature extractors, training, evaluation.

``train(config, out)`` runs ``ctgym train``; ``load(path)`` gives a trained agent behind the
baselines' ``predict``, always masked.
"""

from ctgym.agents.config import TrainConfig, load_train_config
from ctgym.agents.features import SphereConvExtractor, neighbour_table
from ctgym.agents.masked import MaskedAgent
from ctgym.agents.train import FixedSamples, make_env_fn, make_vec_env, train


def load(path, device: str = "cpu") -> MaskedAgent:
    """A trained agent saved by ``ctgym train`` (an SB3 ``.zip`` or its run folder), behind the baselines' ``predict``.

    ``agent.description`` gives its algorithm, path and trained steps.

    Raises:
        ConfigError: no such file, or not a MaskablePPO, PPO or DQN model.
    """
    return MaskedAgent.load(path, device=device)


__all__ = [
    "FixedSamples",
    "MaskedAgent",
    "SphereConvExtractor",
    "TrainConfig",
    "load",
    "load_train_config",
    "make_env_fn",
    "make_vec_env",
    "neighbour_table",
    "train",
]
