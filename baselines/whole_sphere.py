"""The whole-sphere trajectory: every direction of a HEALPix sphere of Nside 9 (972 poses)."""

from __future__ import annotations

from typing import ClassVar

import healpy as hp
import numpy as np
from ctgym.baselines.base import MAX_NSIDE, Param, TourPolicy, nearest_pixels

__all__ = ["WholeSphere", "serpentine_rings"]


def serpentine_rings(nside: int) -> np.ndarray:
    """All pixels of a sphere, ring by ring from north to south, every other ring reversed.

    RING ordering runs west to east (increasing azimuth) along each iso-latitude ring; reversing
    every second ring makes consecutive pixels neighbours on a ring or across adjacent rings, so
    the arm's moves stay short.

    Returns:
        ``(12 nside^2,)`` int64 pixel indices.
    """
    pix = np.arange(hp.nside2npix(nside))
    theta, _ = hp.pix2ang(nside, pix, nest=False)
    _, ring = np.unique(np.round(theta, 12), return_inverse=True)  # RING: rings are contiguous runs
    order = []
    for k in range(ring.max() + 1):
        members = pix[ring == k]
        order.append(members[::-1] if k % 2 else members)
    return np.concatenate(order).astype(np.int64)


class WholeSphere(TourPolicy):
    """The paper's "whole sphere" trajectory on the dense sphere.

    The ``12 nside^2`` directions of a HEALPix sphere of ``nside`` (9: 972 directions) in
    :func:`serpentine_rings` order, each mapped to the dense pixel with the nearest centre;
    repeats (several directions on one dense pixel, when the dense sphere is coarser) are kept
    at their first visit. Masked (attempted, unreachable) pixels are skipped. After the tour
    the remaining dense pixels follow in the dense sphere's serpentine order, so the policy
    always has a valid action. Deterministic.

    With a ``budget`` below what the tour acquires, the tour is thinned evenly over the sphere
    (see ``TourPolicy``), never cut after its first rings (the north cap).

    Args:
        nside: Nside of the trajectory's sphere (paper: 9).
        budget: images in the pool at which the episode ends (scout included); ``None``: the
            whole tour.
    """

    PARAMS: ClassVar[dict[str, Param]] = {"nside": Param(int, 1, MAX_NSIDE)}
    """The constructor's parameters and their ranges."""

    def __init__(self, nside: int = 9, budget: int | None = None):
        super().__init__(budget)
        self.nside = self.PARAMS["nside"].check("nside", nside)

    def __repr__(self) -> str:
        return f"WholeSphere(nside={self.nside}, budget={self.budget!r})"

    def params(self) -> dict:
        return {"nside": self.nside, "budget": self.budget}

    def tour(self, nside: int) -> np.ndarray:
        src = serpentine_rings(self.nside)
        dirs = np.stack(hp.pix2vec(self.nside, src, nest=False), axis=1)  # (N, 3)
        dense = nearest_pixels(dirs, nside)
        _, first = np.unique(dense, return_index=True)
        return dense[np.sort(first)]

    def fallback(self, nside: int) -> np.ndarray:
        return serpentine_rings(nside)
