"""Stable-Baselines3 agents for ctgym: sphere feature extractors, training, evaluation."""

from ctgym.agents.features import SphereConvExtractor, neighbour_table
from ctgym.agents.train import MaskedAgent, make_env_fn, make_vec_env, train


def load(path):
    """A trained agent saved by ``ctgym train`` (an SB3 ``.zip``), behind the baselines' ``predict``."""
    return MaskedAgent.load(path)


__all__ = ["MaskedAgent", "SphereConvExtractor", "load", "make_env_fn", "make_vec_env", "neighbour_table", "train"]
