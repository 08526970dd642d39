"""The anytime curves of a benchmark: the loop reconstruction's ``quality_ref`` against measurement time.

An episode record's ``anytime`` (``ctgym.benchmark.episode.anytime_curve``) holds one point per update
of the loop reconstruction: the scout scan's, then one per acquired loop image (per ``K`` images
with ``env.update_every`` ``K``). Read as what an operator has at hand, the curve is a step
function of the measurement time ``t``: ``q(t) = q_i`` for ``t_i <= t < t_{i+1}``, the last
point's figure from ``t_last`` on (the episode has stopped: its reconstruction stays), undefined
before the scout scan's point ``t_0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["GRID_POINTS", "curve", "grid", "mean_band", "normalised_auc", "values_at"]

GRID_POINTS = 200
"""Times of the common grid the report's figure averages the curves on."""


def curve(record: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """``(time_s, quality_ref)``, float64 ``(n,)`` each, of a record's anytime points with a figure;
    ``None`` for a record without curve (written before the benchmark recorded them) or without
    a finite point."""
    points = record.get("anytime")
    if not points:
        return None
    pairs = [(t, q) for t, q in zip(points["time_s"], points["quality_ref"], strict=True) if q is not None]
    if not pairs:
        return None
    t, q = (np.asarray(v, dtype=np.float64) for v in zip(*pairs, strict=True))
    return t, q


def values_at(t: np.ndarray, q: np.ndarray, times) -> np.ndarray:
    """The step function ``q(t)`` at ``times`` (s): NaN before ``t[0]``, ``q[-1]`` from ``t[-1]`` on."""
    times = np.asarray(times, dtype=np.float64)
    idx = np.searchsorted(t, times, side="right") - 1
    return np.where(idx >= 0, q[np.clip(idx, 0, None)], np.nan)


def normalised_auc(t: np.ndarray, q: np.ndarray) -> float:
    """The area under the step function from the first point to the last, divided by that span:
    ``sum_i q_i (t_{i+1} - t_i) / (t_last - t_0)``, the time-averaged ``quality_ref`` over the
    episode (``q_0`` where the curve is a single point)."""
    span = float(t[-1] - t[0])
    if span <= 0:
        return float(q[0])
    return float(np.sum(q[:-1] * np.diff(t)) / span)


def grid(curves: Sequence[tuple[np.ndarray, np.ndarray]], n: int = GRID_POINTS) -> np.ndarray:
    """``(n,)`` evenly spaced times (s) from the latest first point of ``curves`` (every curve is
    defined there) to their latest last point."""
    start = max(float(t[0]) for t, _ in curves)
    stop = max(float(t[-1]) for t, _ in curves)
    return np.linspace(start, max(stop, start), n)


def mean_band(curves: Sequence[tuple[np.ndarray, np.ndarray]], times: np.ndarray):
    """``(mean, low, high)``, ``(len(times),)`` each: the curves' step functions on ``times``, their
    mean and the lowest and highest of them at each time."""
    values = np.stack([values_at(t, q, times) for t, q in curves])  # (episodes, times)
    return values.mean(axis=0), values.min(axis=0), values.max(axis=0)
