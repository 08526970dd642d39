"""Square pixel windows around the predicted shadows: where the shadow fit looks.

Pixel coordinates are detector ``(row, col)``, pixel centres at integers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Windows", "extract", "make_windows"]


class Windows(NamedTuple):
    """Square pixel windows around sub-pixel centres, for :func:`fit_shadows`.

    Attributes:
        centre: ``(N, 2)`` sub-pixel centres ``(row, col)`` the offsets are taken from.
        rows, cols: ``(N, S)`` integer pixel indices of each window's rows and columns.
        mask: ``(N, S, S)`` bool, pixels used in the fit: within the window's radius and outside
            every other sphere's shadow.
        dr, dc: ``(N, S, S)`` pixel offsets from the centre.
    """

    centre: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    mask: np.ndarray
    dr: np.ndarray
    dc: np.ndarray


def make_windows(centres_rc, radius_px, others_rc=None, others_px=None) -> Windows:
    """Windows of side ``2 ceil(max(radius_px)) + 1`` around ``centres_rc`` ``(N, 2)``.

    ``radius_px`` ``(N,)``: pixels farther from the centre are left out of the fit, and so are
    pixels within ``others_px`` ``(K,)`` of any ``others_rc`` ``(K, 2)`` (the shadows of the
    other spheres) unless that point is the window's own centre. The caller keeps windows inside
    the image.
    """
    c = np.asarray(centres_rc, dtype=np.float64).reshape(-1, 2)
    radius_px = np.broadcast_to(np.asarray(radius_px, dtype=np.float64), (len(c),))
    half = int(np.ceil(radius_px.max())) if len(c) else 0
    offs = np.arange(-half, half + 1)
    base = np.rint(c).astype(int)
    rows = base[:, 0:1] + offs  # (N, S)
    cols = base[:, 1:2] + offs
    dr = np.broadcast_to((rows - c[:, 0:1])[:, :, None], (len(c), len(offs), len(offs)))  # (N, S, S)
    dc = np.broadcast_to((cols - c[:, 1:2])[:, None, :], dr.shape)
    mask = np.hypot(dr, dc) <= radius_px[:, None, None]
    if others_rc is not None and len(others_rc):
        o = np.asarray(others_rc, dtype=np.float64).reshape(-1, 2)
        o_px = np.broadcast_to(np.asarray(others_px, dtype=np.float64), (len(o),))
        gap = np.linalg.norm(c[:, None, :] - o[None, :, :], axis=2)  # (N, K)
        reach = (gap > 1e-6) & (gap < radius_px[:, None] + o_px[None, :] + 1.0)  # a neighbour, not itself
        for i, k in zip(*np.nonzero(reach), strict=True):
            mask[i] &= np.hypot(rows[i][:, None] - o[k, 0], cols[i][None, :] - o[k, 1]) >= o_px[k]
    return Windows(c, rows, cols, mask, dr, dc)


def extract(image: np.ndarray, win: Windows) -> np.ndarray:
    """The image values of each window, ``(N, S, S)`` float64."""
    return np.asarray(image, dtype=np.float64)[win.rows[:, :, None], win.cols[:, None, :]]
