"""Greedy minimum score: the ``s -> inf`` limit of the inverse-power sampler."""

from __future__ import annotations

import numpy as np
from ctgym.baselines.base import Policy, as_generator

__all__ = ["GreedyMinScore"]


class GreedyMinScore(Policy):
    """The valid pixel with the lowest known score.

    Ties (equal normalised scores) go to the lowest index, or, with an ``rng`` and
    ``deterministic=False``, to a uniformly drawn one of them. With no valid known score the
    candidates are all valid pixels, tied.

    Args:
        rng: ``None`` (ties: lowest index), or a ``numpy.random.Generator`` / int seed.
    """

    keys = ("score", "score_known")

    def __init__(self, rng: np.random.Generator | int | None = None):
        self.rng = None if rng is None else as_generator(rng)

    def __repr__(self) -> str:
        return "GreedyMinScore()"

    def params(self) -> dict:
        return {"random_ties": self.rng is not None}

    def reset(self, rng: np.random.Generator | int | None = None) -> None:
        """Set the tie-breaking generator (``None``: ties go to the lowest index)."""
        self.rng = None if rng is None else as_generator(rng)

    def _act(self, obs, valid, deterministic):
        known = valid & (obs["score_known"] > 0.5)
        if known.any():
            scores = np.where(known, obs["score"], np.inf)
            ties = np.flatnonzero(scores == scores.min())
        else:
            ties = np.flatnonzero(valid)
        if self.rng is None or deterministic:
            return int(ties[0])
        return int(ties[self.rng.integers(ties.size)])
