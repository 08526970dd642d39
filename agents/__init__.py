"""Stable-Baselines3 agents for ctgym: sphere feature extractors, training, evaluation."""

from agents.features import SphereConvExtractor, neighbour_table
from agents.train import MaskedAgent, make_env_fn, make_vec_env, train

__all__ = ["MaskedAgent", "SphereConvExtractor", "make_env_fn", "make_vec_env", "neighbour_table", "train"]
