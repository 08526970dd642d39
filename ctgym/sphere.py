"""Absorption-score maps on HEALPix spheres of viewing directions (healpy, RING ordering).

A pixel of the sphere is a viewing direction: the beam direction seen from the sample, the unit
vector of the pixel centre (``healpy.pix2vec``). Every healpy call here passes ``nest=False``.

Per pixel a :class:`ScoreMap` keeps

* ``scores``: float64 absorption score (the L0 score of ``ctgym.ct.score``), ``NaN`` while
  undefined. ``NaN`` never leaves this module: :meth:`ScoreMap.observation` writes 0 and a
  ``score_known`` flag instead.
* ``outcome``: an :class:`Outcome`; ``attempted`` is ``outcome != NOT_ATTEMPTED``.
* ``prior_unreachable``: dense pixels that inherited an unreachable coarse pixel under the
  paper's ``"zero"`` transfer policy. They have weight 0 and are masked as actions.

The paper's loop (section "Score update") uses it as follows: the scout scan fills a coarse map
(Nside 3), :meth:`ScoreMap.from_coarse` transfers it to the dense map (Nside 19), and after
each acquisition at dense pixel ``p`` the session re-scores every acquired pixel
(:meth:`ScoreMap.set_scores`) and spreads the new score of ``p`` over its un-attempted
neighbours (:meth:`ScoreMap.disc_update`). :func:`inverse_power_probabilities` is the paper's
pose-sampling distribution ``p_i = w_i / sum w``, ``w_i = 1 / x_i^s``.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Literal

import healpy as hp
import numpy as np

__all__ = [
    "OBSERVATION_MAP_KEYS",
    "Outcome",
    "ScoreMap",
    "coarse_parent",
    "inverse_power_probabilities",
    "nside_from_npix",
]

OBSERVATION_MAP_KEYS = ("score", "score_known", "attempted", "acquired", "failed", "unreachable", "action_mask")
"""The per-pixel arrays of the environment's observation, in the order :meth:`ScoreMap.observation` gives."""


class Outcome(IntEnum):
    """What happened when a direction was attempted."""

    NOT_ATTEMPTED = 0
    ACQUIRED = 1
    UNREACHABLE = 2
    HARDWARE_FAILURE = 3
    CALIBRATION_FAILURE = 4


def _check_nside(nside) -> int:
    if isinstance(nside, bool) or int(nside) != nside or nside < 1:
        raise ValueError(f"nside must be a positive integer, got {nside!r}")
    return int(nside)


def nside_from_npix(npix: int) -> int:
    """The Nside of a full HEALPix map of ``npix = 12 Nside^2`` pixels; ValueError otherwise."""
    npix = int(npix)
    nside = round(float(np.sqrt(npix / 12.0)))
    if nside < 1 or 12 * nside * nside != npix:
        raise ValueError(f"{npix} is not a HEALPix pixel count 12 * nside**2 (e.g. 108, 768, 972, 4332)")
    return nside


def coarse_parent(coarse_nside: int, nside: int) -> np.ndarray:
    """For every pixel of the dense sphere, the coarse pixel that contains its centre.

    Args:
        coarse_nside: Nside of the coarse sphere.
        nside: Nside of the dense sphere.

    Returns:
        ``(12 nside^2,)`` int64 coarse pixel indices (RING). Each dense pixel has exactly one
        parent, so the children of the coarse pixels partition the dense sphere.
    """
    coarse_nside, nside = _check_nside(coarse_nside), _check_nside(nside)
    theta, phi = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)), nest=False)
    return np.asarray(hp.ang2pix(coarse_nside, theta, phi, nest=False), dtype=np.int64)


def inverse_power_probabilities(scores, valid, s: float) -> np.ndarray:
    """The paper's pose-sampling distribution ``p_i = w_i / sum_j w_j`` with ``w_i = 1 / x_i^s``.

    Computed in log space, ``log w = -s log x`` shifted by its maximum, so that ``s = 20`` with
    scores of several hundred or thousand neither overflows nor underflows before normalising.

    * Only pixels with ``valid`` true and a finite score take part; all others get 0 (a pixel
      with an undefined score has weight 0, as in the paper).
    * A score of 0 has infinite weight (the ``s -> inf`` top): if any valid pixel scores 0, the
      distribution is uniform over the valid zero-score pixels.
    * If no valid pixel has a defined score, the distribution is uniform over the valid pixels.

    Args:
        scores: ``(npix,)`` scores ``>= 0``; ``NaN`` = undefined. Any positive rescaling of all
            scores (e.g. the observation's ``score / max``) gives the same distribution.
        valid: ``(npix,)`` bool, the pixels that may be drawn.
        s: penalty exponent, ``s >= 0`` (the paper uses 5, 10, 20).

    Returns:
        ``(npix,)`` float64 probabilities summing to 1.

    Raises:
        ValueError: no valid pixel, mismatched shapes, a negative score or a bad ``s``.
    """
    x = np.asarray(scores, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if x.ndim != 1 or ok.shape != x.shape:
        raise ValueError(f"scores and valid must be 1-D of one length, got shapes {x.shape} and {ok.shape}")
    if not np.isfinite(s) or s < 0:
        raise ValueError(f"s must be a finite number >= 0, got {s!r}")
    if not ok.any():
        raise ValueError("no valid pixel to draw from (every pixel is attempted or masked)")
    known = ok & np.isfinite(x)
    if np.any(x[known] < 0):
        raise ValueError(f"scores must be >= 0, got minimum {x[known].min()!r}")
    p = np.zeros(x.shape, dtype=np.float64)
    if not known.any():
        p[ok] = 1.0 / ok.sum()
        return p
    zero = known & (x == 0)
    if zero.any() and s > 0:
        p[zero] = 1.0 / zero.sum()
        return p
    with np.errstate(divide="ignore"):
        logw = -s * np.log(x[known])  # s == 0 with zero scores: -0 * -inf is NaN, handled below
    logw = np.nan_to_num(logw, nan=0.0)
    w = np.exp(logw - logw.max())
    p[known] = w / w.sum()
    return p


class ScoreMap:
    """Absorption scores, outcomes and masks over the pixels of one HEALPix sphere (RING).

    Args:
        nside: HEALPix Nside; the map has ``12 nside^2`` pixels.
    """

    def __init__(self, nside: int):
        self.nside = _check_nside(nside)
        self.npix = hp.nside2npix(self.nside)
        self._scores = np.full(self.npix, np.nan, dtype=np.float64)  # (npix,)
        self._outcome = np.zeros(self.npix, dtype=np.int8)  # (npix,) Outcome values
        self._prior_unreachable = np.zeros(self.npix, dtype=bool)  # (npix,)

    def __repr__(self) -> str:
        counts = {o.name.lower(): int((self._outcome == o).sum()) for o in Outcome if o}
        return (
            f"ScoreMap(nside={self.nside}, known={int(self.known.sum())}, "
            f"prior_unreachable={int(self._prior_unreachable.sum())}, "
            + ", ".join(f"{k}={v}" for k, v in counts.items())
            + ")"
        )

    # ---- read-only views -------------------------------------------------------------------
    @staticmethod
    def _readonly(a: np.ndarray) -> np.ndarray:
        v = a.view()
        v.setflags(write=False)
        return v

    @property
    def scores(self) -> np.ndarray:
        """``(npix,)`` float64 scores, ``NaN`` where undefined (read-only view)."""
        return self._readonly(self._scores)

    @property
    def known(self) -> np.ndarray:
        """``(npix,)`` bool: the score is defined."""
        return np.isfinite(self._scores)

    @property
    def outcome(self) -> np.ndarray:
        """``(npix,)`` int8 :class:`Outcome` values (read-only view)."""
        return self._readonly(self._outcome)

    @property
    def attempted(self) -> np.ndarray:
        """``(npix,)`` bool: the direction was tried, whatever came of it."""
        return self._outcome != Outcome.NOT_ATTEMPTED

    @property
    def acquired(self) -> np.ndarray:
        return self._outcome == Outcome.ACQUIRED

    @property
    def failed(self) -> np.ndarray:
        """``(npix,)`` bool: a hardware or calibration failure."""
        return (self._outcome == Outcome.HARDWARE_FAILURE) | (self._outcome == Outcome.CALIBRATION_FAILURE)

    @property
    def unreachable(self) -> np.ndarray:
        """``(npix,)`` bool: found unreachable here, or inherited an unreachable coarse pixel."""
        return (self._outcome == Outcome.UNREACHABLE) | self._prior_unreachable

    @property
    def prior_unreachable(self) -> np.ndarray:
        """``(npix,)`` bool: under an unreachable coarse pixel (``"zero"`` transfer); weight 0, masked."""
        return self._readonly(self._prior_unreachable)

    @property
    def valid(self) -> np.ndarray:
        """``(npix,)`` bool action mask: not attempted and not (prior) unreachable."""
        return ~self.attempted & ~self.unreachable

    # ---- pixels and directions -------------------------------------------------------------
    def _pixels(self, pixels) -> np.ndarray:
        idx = np.asarray(pixels)
        if idx.dtype == bool or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"pixels must be integer indices, got dtype {idx.dtype}")
        if idx.size and (idx.min() < 0 or idx.max() >= self.npix):
            bad = idx[(idx < 0) | (idx >= self.npix)].reshape(-1)[0]
            raise ValueError(f"pixel {int(bad)} is outside 0..{self.npix - 1} (nside {self.nside})")
        return idx.astype(np.int64)

    def direction(self, pixels) -> np.ndarray:
        """Unit beam direction(s) of pixel centre(s) in the sample frame: ``(3,)`` or ``(N, 3)``."""
        idx = self._pixels(pixels)
        return np.stack(hp.pix2vec(self.nside, idx, nest=False), axis=-1)

    def directions(self) -> np.ndarray:
        """``(npix, 3)`` unit directions of all pixel centres."""
        return self.direction(np.arange(self.npix))

    def pixel_of(self, direction) -> int | np.ndarray:
        """The pixel containing direction(s) ``(3,)`` or ``(N, 3)`` (need not be normalised)."""
        d = np.asarray(direction, dtype=np.float64)
        if d.shape[-1:] != (3,) or not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=-1) == 0):
            raise ValueError(f"direction must be non-zero finite (3,) or (N, 3), got shape {d.shape}")
        pix = hp.vec2pix(self.nside, d[..., 0], d[..., 1], d[..., 2], nest=False)
        return int(pix) if d.ndim == 1 else np.asarray(pix, dtype=np.int64)

    # ---- updates ----------------------------------------------------------------------------
    def set_outcome(self, pixel: int, outcome: Outcome) -> None:
        """Record what came of attempting ``pixel``. A pixel is attempted at most once."""
        (idx,) = self._pixels([pixel])
        outcome = Outcome(outcome)
        if outcome == Outcome.NOT_ATTEMPTED:
            raise ValueError("set_outcome needs an attempt's outcome, not NOT_ATTEMPTED")
        if self._outcome[idx] != Outcome.NOT_ATTEMPTED:
            raise ValueError(f"pixel {idx} was already attempted ({Outcome(self._outcome[idx]).name})")
        self._outcome[idx] = outcome

    def set_scores(self, pixels, scores) -> None:
        """Set the scores of ``pixels`` (e.g. the re-scored acquired poses). Scores are finite, >= 0."""
        idx = self._pixels(pixels).reshape(-1)
        x = np.asarray(scores, dtype=np.float64).reshape(-1)
        if x.shape != idx.shape:
            raise ValueError(f"{idx.size} pixels but {x.size} scores")
        if not np.all(np.isfinite(x)) or np.any(x < 0):
            raise ValueError(f"scores must be finite and >= 0, got {x[~np.isfinite(x) | (x < 0)][:3]!r}")
        self._scores[idx] = x

    def disc_update(self, pixel: int, score: float, r_rad: float) -> np.ndarray:
        """Spread a newly measured ``score`` of ``pixel`` to its un-attempted neighbours.

        The neighbours are ``healpy.query_disc(nside, centre of pixel, r_rad, inclusive=False)``:
        the pixels whose *centres* lie within ``r_rad`` of the centre of ``pixel``. Pixels merely
        overlapping the disc are not included, and a disc smaller than the pixel spacing holds
        no neighbour. Of these, every pixel not yet attempted takes ``score`` (``pixel`` itself
        is attempted and is left alone; set its own score with :meth:`set_scores`). Prior
        unreachable pixels take the score too but stay masked.

        At Nside 19 such discs hold, centre excluded, 8, 32 and about 71 pixels for r = 5, 10,
        15 deg (paper: 8, 32, 78; a 15 deg cap has the area of only 73.8 pixels).

        Args:
            pixel: the acquired pixel.
            score: its new score, finite and >= 0.
            r_rad: disc radius, radians (the config's ``r_deg``, converted).

        Returns:
            The indices of the pixels updated.
        """
        (idx,) = self._pixels([pixel])
        if not np.isfinite(score) or score < 0:
            raise ValueError(f"score must be finite and >= 0, got {score!r}")
        if not np.isfinite(r_rad) or not 0 <= r_rad <= np.pi:
            raise ValueError(f"r_rad must be in [0, pi] radians, got {r_rad!r}")
        vec = np.asarray(hp.pix2vec(self.nside, int(idx), nest=False))
        disc = np.asarray(hp.query_disc(self.nside, vec, float(r_rad), inclusive=False, nest=False), dtype=np.int64)
        disc = disc[(disc != idx) & ~self.attempted[disc]]
        self._scores[disc] = float(score)
        return disc

    # ---- transfer and distribution ----------------------------------------------------------
    @classmethod
    def from_coarse(
        cls,
        coarse: ScoreMap,
        nside: int,
        unreachable: Literal["zero", "positive"] = "zero",
        fill_score: float | None = None,
    ) -> ScoreMap:
        """A dense map initialised from a coarse (scout) map.

        Each dense pixel takes the score of the coarse pixel containing its centre
        (:func:`coarse_parent`). Nothing on the dense map is attempted yet. Dense pixels under a
        coarse pixel that

        * was acquired: take its score;
        * was unreachable: with ``unreachable="zero"`` (the paper's choice) stay undefined and are
          flagged ``prior_unreachable`` (weight 0, masked); with ``"positive"`` they are left
          unmasked and take ``fill_score`` -- by default the highest known coarse score, so they
          rank with the worst known direction and their borders may still be tried, as the
          paper's discussion proposes. If no coarse score is known they stay undefined (and
          unmasked);
        * failed otherwise (hardware, calibration) or was never attempted: stay undefined.

        Args:
            coarse: the scout map.
            nside: dense Nside, ``>= coarse.nside``.
            unreachable: ``"zero"`` or ``"positive"``.
            fill_score: the ``"positive"`` score, ``>= 0``; default the maximum known coarse score.
        """
        if not isinstance(coarse, ScoreMap):
            raise TypeError(f"coarse must be a ScoreMap, got {type(coarse).__name__}")
        nside = _check_nside(nside)
        if nside < coarse.nside:
            raise ValueError(f"dense nside ({nside}) must be >= coarse nside ({coarse.nside})")
        if unreachable not in ("zero", "positive"):
            raise ValueError(f"unreachable must be 'zero' or 'positive', got {unreachable!r}")
        dense = cls(nside)
        parent = coarse_parent(coarse.nside, nside)  # (npix_dense,)
        acquired = coarse.acquired[parent]
        dense._scores[acquired] = coarse._scores[parent][acquired]
        under_unreachable = coarse._outcome[parent] == Outcome.UNREACHABLE
        if unreachable == "zero":
            dense._prior_unreachable[under_unreachable] = True
        else:
            known = coarse.known & coarse.acquired
            if fill_score is None:
                fill = float(coarse._scores[known].max()) if known.any() else np.nan
            else:
                fill = float(fill_score)
                if not np.isfinite(fill) or fill < 0:
                    raise ValueError(f"fill_score must be finite and >= 0, got {fill_score!r}")
            dense._scores[under_unreachable] = fill
        return dense

    def weights(self, s: float) -> np.ndarray:
        """``(npix,)`` float64 sampling probabilities ``w_i / sum w``, ``w = 1/x^s`` over the valid
        pixels (see :func:`inverse_power_probabilities`)."""
        return inverse_power_probabilities(self._scores, self.valid, s)

    def observation(self) -> dict[str, np.ndarray]:
        """The per-pixel arrays of the environment observation, float32 ``(npix,)`` each.

        ``score`` is ``score / max known score`` in [0, 1] (all 0 while the maximum is 0), and 0
        where undefined; ``score_known`` flags the defined ones; ``attempted``, ``acquired``,
        ``failed`` (hardware or calibration), ``unreachable`` (found or prior) and
        ``action_mask`` (= :attr:`valid`) are 0/1.
        """
        known = self.known
        top = float(self._scores[known].max()) if known.any() else 0.0
        score = np.zeros(self.npix, dtype=np.float64)
        if top > 0:
            score[known] = self._scores[known] / top
        arrays = {
            "score": score,
            "score_known": known,
            "attempted": self.attempted,
            "acquired": self.acquired,
            "failed": self.failed,
            "unreachable": self.unreachable,
            "action_mask": self.valid,
        }
        return {k: np.asarray(arrays[k], dtype=np.float32) for k in OBSERVATION_MAP_KEYS}

    def copy(self) -> ScoreMap:
        out = ScoreMap(self.nside)
        out._scores[:] = self._scores
        out._outcome[:] = self._outcome
        out._prior_unreachable[:] = self._prior_unreachable
        return out
