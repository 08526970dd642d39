"""Stable-Baselines3 agents for ctgym: sphere feature extractors, training, evaluation."""

from agents.features import SphereConvExtractor, neighbour_table
from agents.train import MaskedAgent, make_env_fn, make_vec_env, train

__all__ = ["SphereConvExtractor", "neighbour_table", "MaskedAgent", "make_env_fn", "make_vec_env", "train"]
