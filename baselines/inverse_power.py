"""The paper's reference policy: inverse-power sampling of absorption scores."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from ctgym.baselines.base import Param, Policy, StoppingRule, as_generator

from ctgym.sphere import inverse_power_probabilities

__all__ = ["InversePowerSampler"]


class InversePowerSampler(Policy):
    """Draw the next pose from ``p_i = w_i / sum w``, ``w_i = 1 / x_i^s`` (paper, "Pose sampling").

    Only valid (masked-in) pixels with a known score have weight; a zero score is the
    ``s -> inf`` top (uniform among the valid zero-score pixels); with no valid known score the
    draw is uniform among the valid pixels (:func:`ctgym.sphere.inverse_power_probabilities`,
    computed in log space). The observation's normalised scores give the same distribution as
    the raw scores. ``deterministic=True`` plays the mode: the lowest valid known score
    (ties: lowest index).

    Args:
        r_deg: disc radius of the score update the acquisition loop uses with this policy, deg
            (kept as an attribute; the policy itself does not use it).
        s: penalty exponent, ``>= 0`` (paper: 20).
        rng: ``numpy.random.Generator``, int seed, or ``None`` (fresh entropy).
        stop: the stopping rule's ``eps`` (:class:`ctgym.baselines.base.StoppingRule`): play the
            stop action once the loop's ``quality_ref`` gained less than ``stop`` over the last 10
            images; ``None`` (default): never stop. Needs ``env.stop_action``.
    """

    keys = ("score", "score_known")

    PARAMS: ClassVar[dict[str, Param]] = {"r_deg": Param(float, 0, 180), "s": Param(float, 0), "stop": StoppingRule.EPS}
    """The constructor's parameters and their ranges (a spec's ``r`` and ``s`` become the
    config's ``sphere.r_deg`` and ``sphere.s``, whose ranges are narrower; ``stop`` is the
    stopping rule's ``eps``)."""

    def __init__(
        self,
        r_deg: float = 5.0,
        s: float = 20.0,
        rng: np.random.Generator | int | None = None,
        stop: float | None = None,
    ):
        self.r_deg = self.PARAMS["r_deg"].check("r_deg", r_deg)
        self.s = self.PARAMS["s"].check("s", s)
        self.rng = as_generator(rng)
        self.stop_rule = None if stop is None else StoppingRule(stop)

    @property
    def stop(self) -> float | None:
        """The stopping rule's ``eps``, or ``None`` (never stops)."""
        return None if self.stop_rule is None else self.stop_rule.eps

    def __repr__(self) -> str:
        stop = "" if self.stop is None else f", stop={self.stop!r}"
        return f"{type(self).__name__}(r_deg={self.r_deg!r}, s={self.s!r}{stop})"

    def params(self) -> dict:
        return {"r_deg": self.r_deg, "s": self.s, **({} if self.stop is None else {"stop": self.stop})}

    def reset(self, rng: np.random.Generator | int | None = None) -> None:
        """Restart the random stream (e.g. at an episode's reset with its seed)."""
        self.rng = as_generator(rng)

    def weights(self, scores, valid) -> np.ndarray:
        """``(npix,)`` probabilities for ``(npix,)`` scores (``NaN`` = unknown) and a valid mask."""
        return inverse_power_probabilities(scores, valid, self.s)

    def _act(self, obs, valid, deterministic):
        scores = np.where(obs["score_known"] > 0.5, obs["score"], np.nan)
        p = self.weights(scores, valid)
        if deterministic:
            return int(np.argmax(p))
        cdf = np.cumsum(p)
        # cdf[i-1] <= u < cdf[i] picks i, so p[i] > 0: never a weight-0 pixel
        i = int(np.searchsorted(cdf, self.rng.random() * cdf[-1], side="right"))
        return min(i, int(np.flatnonzero(p)[-1]))  # u rounded up to cdf[-1]: the last weighted pixel
