"""Random poses: dense directions drawn uniformly without replacement."""

from __future__ import annotations

import numpy as np
from ctgym.baselines.base import Policy, as_generator

__all__ = ["RandomPoses"]


class RandomPoses(Policy):
    """Each step a pixel drawn uniformly among the valid ones (the paper's "random" trajectory).

    Attempted pixels are masked, so over an episode the draws are without replacement. The
    uniform distribution has no single mode, so ``deterministic=True`` draws as well (SB3's
    ``evaluate_policy`` asks for deterministic actions by default; a fixed "mode" would turn this
    baseline into a raster scan).

    Args:
        rng: ``numpy.random.Generator``, int seed, or ``None`` (fresh entropy).
    """

    def __init__(self, rng: np.random.Generator | int | None = None):
        self.rng = as_generator(rng)

    def __repr__(self) -> str:
        return "RandomPoses()"

    def reset(self, rng: np.random.Generator | int | None = None) -> None:
        """Restart the random stream (e.g. at an episode's reset with its seed)."""
        self.rng = as_generator(rng)

    def _act(self, obs, valid, deterministic):
        choices = np.flatnonzero(valid)
        return int(choices[self.rng.integers(choices.size)])
