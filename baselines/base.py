"""What the baseline policies share: observation handling, the SB3 ``predict`` loop, random
generators, nearest-pixel mapping and fixed-order (tour) policies.

The observation is the environment's Dict of float32 arrays over the dense sphere's pixels
(RING ordering): ``score`` (score / max known, 0 where unknown), ``score_known``,
``attempted``, ``acquired``, ``failed``, ``unreachable``, ``action_mask`` (1 = valid action), and
scalars ``budget_used``, ``time_used``. A single observation has ``(npix,)`` arrays, a batch
from an SB3 vec env ``(n_envs, npix)``. The dense Nside is derived from ``npix = 12 Nside^2``.

The observation holds no reconstruction figure. What the environment reports besides it (its
``info``: the loop figures ``quality_ref`` after each update, ``n_acquired``) reaches a policy
through :meth:`Policy.observe`, which the episode's driver (``ctgym run``, the benchmark) calls
after ``reset`` and after each ``step``; the stopping rule (:class:`StoppingRule`) reads it there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import healpy as hp
import numpy as np

from ctgym.errors import ConfigError
from ctgym.sphere import nside_from_npix

__all__ = [
    "MAX_NSIDE",
    "Param",
    "Policy",
    "StoppingRule",
    "TourPolicy",
    "as_generator",
    "evenly_spaced",
    "nearest_pixels",
    "pixel_directions",
    "split_observation",
]


@dataclass(frozen=True)
class Param:
    """A policy parameter's type (``int`` or ``float``) and closed range ``[low, high]``
    (``None``: unbounded that side); a value must be finite. The one declaration of each range:
    the constructors check their arguments with it, ``ctgym.policies.parse_policy`` a spec's."""

    kind: type
    low: float | None = None
    high: float | None = None

    @classmethod
    def of_field(cls, kind: type, model, name: str) -> Param:
        """The range of a config field (its pydantic ``ge`` and ``le``)."""
        low = high = None
        for bound in model.model_fields[name].metadata:
            low = getattr(bound, "ge", low)
            high = getattr(bound, "le", high)
        return cls(kind, low, high)

    def allowed(self) -> str:
        """What is allowed, in words: ``"an integer from 1 to 256"``, ``"a finite number >= 0"``."""
        what = "an integer" if self.kind is int else "a finite number"
        if self.low is not None and self.high is not None:
            return f"{what} from {self.low:g} to {self.high:g}"
        if self.low is not None:
            return f"{what} >= {self.low:g}"
        if self.high is not None:
            return f"{what} <= {self.high:g}"
        return what

    def contains(self, value) -> bool:
        """Whether ``value`` is a number of this kind within the range."""
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            return False
        v = float(value)
        if not math.isfinite(v) or (self.kind is int and v != int(v)):
            return False
        return (self.low is None or v >= self.low) and (self.high is None or v <= self.high)

    def check(self, name: str, value):
        """``value`` as ``kind``.

        Raises:
            ConfigError: ``value`` is outside the range, not finite or not of the kind; the
                message names ``name``, the value and what is allowed.
        """
        if not self.contains(value):
            raise ConfigError(f"{name} must be {self.allowed()}, got {value!r}")
        return self.kind(value)


def _max_nside() -> int:
    from ctgym.config import SphereConfig

    return int(Param.of_field(int, SphereConfig, "loop_nside").high)


MAX_NSIDE = _max_nside()
"""The finest sphere a tour is laid on: that of the finest dense sphere (``sphere.loop_nside``)."""


def as_generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    """A ``numpy.random.Generator``: the one given, one seeded with an int, or (``None``) one
    seeded from fresh OS entropy (not reproducible). Never the global RNG."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        return np.random.default_rng(rng)
    raise TypeError(f"rng must be a numpy.random.Generator, an int seed or None, got {type(rng).__name__}")


def split_observation(observation: Mapping[str, Any], keys: tuple[str, ...]) -> tuple[list[dict], bool]:
    """Split an observation into per-environment dicts of ``(npix,)`` float arrays.

    Args:
        observation: the env's Dict observation, single or batched.
        keys: the per-pixel keys the policy reads (``action_mask`` is always read).

    Returns:
        ``(rows, batched)``: one dict per environment, and whether the input was a batch.
    """
    if not isinstance(observation, Mapping):
        raise TypeError(f"observation must be the environment's Dict observation, got {type(observation).__name__}")
    keys = tuple(dict.fromkeys(("action_mask", *keys)))
    missing = [k for k in keys if k not in observation]
    if missing:
        raise KeyError(f"observation lacks {missing}; it has {sorted(observation)}")
    arrays = {k: np.asarray(observation[k], dtype=np.float64) for k in keys}
    shape = arrays["action_mask"].shape
    if len(shape) not in (1, 2):
        raise ValueError(f"action_mask must be (npix,) or (n_envs, npix), got shape {shape}")
    for k, a in arrays.items():
        if a.shape != shape:
            raise ValueError(f"observation[{k!r}] has shape {a.shape}, action_mask has {shape}")
    nside_from_npix(shape[-1])  # raises unless npix = 12 nside^2
    batched = len(shape) == 2
    if not batched:
        arrays = {k: a[None] for k, a in arrays.items()}
    rows = [{k: a[i] for k, a in arrays.items()} for i in range(arrays["action_mask"].shape[0])]
    return rows, batched


def pixel_directions(nside: int) -> np.ndarray:
    """``(12 nside^2, 3)`` unit directions of the pixel centres (RING)."""
    return np.stack(hp.pix2vec(nside, np.arange(hp.nside2npix(nside)), nest=False), axis=1)


def nearest_pixels(directions, nside: int) -> np.ndarray:
    """The pixel whose centre is nearest to each direction (largest dot product; ties: lowest index).

    Unlike ``vec2pix`` (the pixel *containing* a direction) this is the nearest centre.

    Args:
        directions: ``(N, 3)`` directions (normalised here).
        nside: Nside of the target sphere.

    Returns:
        ``(N,)`` int64 RING pixel indices.
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.argmax(d @ pixel_directions(nside).T, axis=1).astype(np.int64)  # (N, npix) -> (N,)


class StoppingRule:
    """Stop when the loop's ``quality_ref`` gained less than ``eps`` over the last ``WINDOW``
    acquired images.

    It keeps, per environment, the ``(n_acquired, quality_ref)`` of every ``info`` that carries
    the loop figures (the reset's, of the scout scan, and each update's). It fires once the newest
    entry ``(n, q)`` has an earlier one ``(n0, q0)`` with ``n0 <= n - WINDOW`` and, for the
    latest such ``n0``, ``q - q0 < eps``. With ``env.update_every`` 1 that is the gain over
    exactly the last ``WINDOW`` images; with ``K > 1`` the figures exist only at updates, so
    the gain is over the last ``WINDOW`` images rounded up to whole updates (exactly ``WINDOW``
    where ``K`` divides it, 12 images for ``K = 3``) and the rule is decided only at updates.
    An ``info`` with fewer images than the newest entry starts a new episode's history.
    """

    WINDOW = 10
    EPS = Param(float, 0)
    """The range of ``eps`` (a spec's ``stop``)."""

    def __init__(self, eps: float):
        self.eps = self.EPS.check("stop", eps)
        self._history: dict[int, list[tuple[int, float]]] = {}

    def observe(self, info: Mapping[str, Any], row: int = 0) -> None:
        """Take one environment's ``info`` (``row``: its index in a batch)."""
        if "quality_ref" not in info:
            return
        n, q = int(info["n_acquired"]), float(info["quality_ref"])
        history = self._history.setdefault(row, [])
        if history and n < history[-1][0]:  # a new episode
            history.clear()
        history.append((n, q))

    def fires(self, row: int = 0) -> bool:
        """Whether environment ``row`` should stop now."""
        history = self._history.get(row, [])
        if not history:
            return False
        n, q = history[-1]
        earlier = [q0 for n0, q0 in history if n0 <= n - self.WINDOW]
        return bool(earlier) and q - earlier[-1] < self.eps


class Policy:
    """A policy answering Stable-Baselines3's ``predict``; subclasses implement :meth:`_act`.

    ``_act`` gets one environment's observation (a dict of ``(npix,)`` float64 arrays) and the
    boolean mask of valid actions, and returns a valid pixel index. A policy with a
    ``stop_rule`` plays the environment's stop action (index ``npix``, ``env.stop_action``)
    once the rule fires on what :meth:`observe` was given.
    """

    stop_rule: StoppingRule | None = None
    """The rule that ends the scan (``None``: the policy never stops; the budget ends it)."""

    keys: tuple[str, ...] = ()
    """Per-pixel observation keys the policy reads besides ``action_mask``."""

    _row: int = 0
    """Index of the environment of a batch that ``_act`` is answering."""

    def params(self) -> dict:
        """The parameters that decide the policy's choices (JSON-able), for reports."""
        return {}

    def _act(self, obs: dict[str, np.ndarray], valid: np.ndarray, deterministic: bool) -> int:
        raise NotImplementedError

    def observe(self, info) -> None:
        """Take the environment's ``info`` after ``reset`` or ``step``: a dict, or for a batch a
        sequence of them, one per environment. Only a ``stop_rule`` reads it."""
        if self.stop_rule is None:
            return
        for row, one in enumerate([info] if isinstance(info, Mapping) else info):
            self.stop_rule.observe(one, row)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """The next dense pixel(s): an ``int`` for a single observation, an ``(n_envs,)`` int64
        array for a batch; ``state`` is passed through unchanged. Never a masked pixel; ``npix``
        (the stop action) where the ``stop_rule`` fires.

        Raises:
            ValueError: an environment has no valid action left.
        """
        rows, batched = split_observation(observation, self.keys)
        actions = []
        for i, obs in enumerate(rows):
            valid = obs["action_mask"] > 0.5
            if not valid.any():
                raise ValueError(f"environment {i}: every action is masked; nothing to choose")
            if self.stop_rule is not None and self.stop_rule.fires(i):
                actions.append(valid.size)
                continue
            self._row = i
            a = int(self._act(obs, valid, deterministic))
            assert valid[a], f"{type(self).__name__} chose masked pixel {a}"
            actions.append(a)
        return (np.asarray(actions, dtype=np.int64) if batched else actions[0]), state


class TourPolicy(Policy):
    """A fixed visiting order: the first valid pixel of :meth:`tour` is played.

    Without a ``budget`` the policy is stateless: the observation's ``attempted``/``action_mask``
    says how far the tour has got, so a batch of environments, a retry after a failure or a
    reset needs no bookkeeping. Once every tour pixel is attempted or masked the policy goes on
    with :meth:`fallback`, the remaining pixels in a fixed order, so it never returns a masked
    action while a valid one exists.

    With a ``budget`` (images in the pool at which the episode ends, scout included, as the
    environment's) smaller than what the tour would acquire, the tour is thinned evenly instead
    of cut short: the policy plans ``budget - acquired`` pixels spread evenly along the tour's
    valid pixels (every ``k``-th at a real-valued stride, so each part of the sphere the tour
    covers keeps its share) and plays them in tour order; when a plan runs out before the
    budget (failed poses), the rest of the budget is planned the same way over the tour's
    remaining valid pixels. Plans are kept per environment of a batch; an observation with
    fewer attempted pixels than the last one starts a new plan (a new episode).
    """

    keys = ("attempted", "acquired")

    def __init__(self, budget: int | None = None):
        if budget is not None and (isinstance(budget, bool) or int(budget) != budget or budget < 1):
            raise ValueError(f"budget must be a positive integer or None, got {budget!r}")
        self.budget = None if budget is None else int(budget)
        self._orders: dict[int, np.ndarray] = {}
        self._plans: dict[int, tuple[int, list[int]]] = {}  # env index -> (attempted seen, plan)

    def params(self) -> dict:
        return {"budget": self.budget}

    def tour(self, nside: int) -> np.ndarray:
        """The policy's own pixels on the dense sphere of ``nside``, in visiting order, no repeats."""
        raise NotImplementedError

    def fallback(self, nside: int) -> np.ndarray:
        """All dense pixels in the order the remaining ones are played after the tour."""
        raise NotImplementedError

    def order(self, nside: int) -> np.ndarray:
        """The tour followed by the fallback pixels not on it: a permutation of all pixels."""
        if nside not in self._orders:
            tour = np.asarray(self.tour(nside), dtype=np.int64)
            assert np.unique(tour).size == tour.size, "a tour visits each pixel once"
            rest = np.asarray(self.fallback(nside), dtype=np.int64)
            rest = rest[~np.isin(rest, tour)]
            order = np.concatenate([tour, rest])
            assert np.array_equal(np.sort(order), np.arange(hp.nside2npix(nside)))
            self._orders[nside] = order
        return self._orders[nside]

    def tour_left(self, observation: Mapping[str, Any]) -> int:
        """How many of the tour's pixels are still valid in a single observation."""
        valid = np.asarray(observation["action_mask"]) > 0.5
        return int(valid[np.asarray(self.tour(nside_from_npix(valid.size)), dtype=np.int64)].sum())

    def _act(self, obs, valid, deterministic):
        nside = nside_from_npix(valid.size)
        if self.budget is not None:
            pixel = self._planned(obs, valid, nside)
            if pixel is not None:
                return pixel
        order = self.order(nside)
        return int(order[np.argmax(valid[order])])

    def _planned(self, obs, valid, nside: int) -> int | None:
        """The next pixel of the thinned plan of this environment, or ``None`` (plain order)."""
        attempted = int(np.count_nonzero(obs["attempted"] > 0.5))
        seen, plan = self._plans.get(self._row, (-1, []))
        if attempted < seen:  # a new episode
            plan = []
        plan = [p for p in plan if valid[p]]
        if not plan:
            need = self.budget - int(np.count_nonzero(obs["acquired"] > 0.5))
            tour = np.asarray(self.tour(nside), dtype=np.int64)
            free = tour[valid[tour]]
            if need < 1 or free.size == 0:
                self._plans[self._row] = (attempted, [])
                return None
            plan = free[evenly_spaced(free.size, need)].tolist() if need < free.size else free.tolist()
        self._plans[self._row] = (attempted, plan)
        return int(plan[0])


def evenly_spaced(total: int, count: int) -> np.ndarray:
    """``count`` indices of ``range(total)`` at a real-valued stride ``total / count``, centred
    in their strides (``floor((k + 1/2) total / count)``), increasing; all of them when ``count >= total``."""
    if count >= total:
        return np.arange(total, dtype=np.int64)
    return np.floor((np.arange(count) + 0.5) * total / count).astype(np.int64)
