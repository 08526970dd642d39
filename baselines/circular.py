"""A conventional single-axis circular trajectory mapped onto the dense sphere."""

from __future__ import annotations

from typing import ClassVar

import healpy as hp
import numpy as np
from ctgym.baselines.base import MAX_NSIDE, Param, TourPolicy, nearest_pixels, pixel_directions

from ctgym.geometry import rotation_matrix

__all__ = ["Circular"]


class Circular(TourPolicy):
    """Directions on one great circle, in order, as a turntable scanner would take them.

    Untilted the sample turns about its ``z`` axis and the beam direction runs along the
    equator, ``d_k = (cos a_k, sin a_k, 0)``, ``a_k = a_0 + 2 pi k / n_views``. ``tilt_deg`` tilts
    the rotation axis about the sample's ``y`` axis (as ``ConeBeamGeometry.circular`` does).
    ``a_0`` is the azimuth of the first pixel of the dense sphere's equatorial ring, so that
    untilted with ``n_views = 4 nside`` every direction lands on its own equatorial pixel.
    Directions are mapped to the nearest dense pixel (repeats kept at their first visit) and
    masked ones skipped.

    A circle holds only about ``4 nside`` dense pixels, fewer than a budget may ask for. After
    it the remaining pixels follow by distance from the circle's plane (the band above it, then
    the band below, each in azimuth order), so the policy always has a valid action.

    With a ``budget`` below what the circle acquires, its directions are thinned evenly along
    the circle (see ``TourPolicy``), never cut after the first arc.

    Args:
        n_views: directions on the circle; ``None``: ``4 nside`` of the dense sphere.
        tilt_deg: tilt of the rotation axis, degrees.
        budget: images in the pool at which the episode ends (scout included); ``None``: the
            whole circle.
    """

    PARAMS: ClassVar[dict[str, Param]] = {"n_views": Param(int, 1, 12 * MAX_NSIDE**2), "tilt_deg": Param(float)}
    """The constructor's parameters and their ranges (``n_views`` also ``None``); more views
    than the finest dense sphere has pixels would only repeat pixels."""

    def __init__(self, n_views: int | None = None, tilt_deg: float = 0.0, budget: int | None = None):
        super().__init__(budget)
        self.n_views = None if n_views is None else self.PARAMS["n_views"].check("n_views", n_views)
        self.tilt_deg = self.PARAMS["tilt_deg"].check("tilt_deg", tilt_deg)

    def __repr__(self) -> str:
        return f"Circular(n_views={self.n_views!r}, tilt_deg={self.tilt_deg!r}, budget={self.budget!r})"

    def params(self) -> dict:
        return {"n_views": self.n_views, "tilt_deg": self.tilt_deg, "budget": self.budget}

    def _frame(self) -> np.ndarray:
        """``(3, 3)`` rotation taking the untilted circle to the tilted one."""
        return rotation_matrix([0.0, 1.0, 0.0], np.radians(self.tilt_deg))

    def directions(self, nside: int) -> np.ndarray:
        """``(n_views, 3)`` unit beam directions on the circle, in order."""
        n = 4 * nside if self.n_views is None else self.n_views
        eq = np.flatnonzero(np.abs(pixel_directions(nside)[:, 2]) < 1e-12)
        a0 = hp.pix2ang(nside, int(eq[0]), nest=False)[1]
        a = a0 + 2 * np.pi * np.arange(n) / n
        flat = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)  # (n, 3)
        return flat @ self._frame().T

    def tour(self, nside: int) -> np.ndarray:
        dense = nearest_pixels(self.directions(nside), nside)
        _, first = np.unique(dense, return_index=True)
        return dense[np.sort(first)]

    def fallback(self, nside: int) -> np.ndarray:
        local = pixel_directions(nside) @ self._frame()  # (npix, 3) in the circle's frame
        height = np.round(np.abs(local[:, 2]), 9)
        below = local[:, 2] < -1e-12
        azimuth = np.mod(np.arctan2(local[:, 1], local[:, 0]), 2 * np.pi)
        return np.lexsort((azimuth, below, height)).astype(np.int64)
