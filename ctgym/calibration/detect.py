"""Finding the calibration spheres' shadows in a ``-log`` image and measuring their centres.

Three steps, each usable alone:

* :func:`detect_blobs` -- OpenCV: background suppression by a morphological top-hat (the spheres
  are the strongest *compact* absorbers; plates, body edges and smooth backgrounds are wider than
  the kernel), a threshold relative to the spheres' own peak, connected components, and
  intensity-weighted moments (centre, area, axis ratio) for each.
* :func:`match_blobs` -- Hungarian assignment of blobs to the predicted sphere centres with a
  gating distance, so that a missing or an extra blob changes nothing else.
* :func:`fit_shadows` -- the sub-pixel estimate at full resolution: a linear least-squares fit
  of a quadratic background plus the exact image of the sphere at the current pose estimate
  (:func:`render_sphere_windows`) and its derivatives, whose coefficients give the shadow's
  shift from where the estimate puts it. The template carries the cone-beam offset between a
  shadow's centre and the projection of the sphere's centre, so nothing is left to correct.

Pixel coordinates are detector ``(row, col)``, pixel centres at integers.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from ctgym.geometry import ConeBeamGeometry

__all__ = [
    "Blobs",
    "ShadowFit",
    "Windows",
    "detect_blobs",
    "extract",
    "fit_shadows",
    "make_windows",
    "match_blobs",
    "render_sphere_windows",
]

_DETECT_RADIUS_PX = 6.0
"""Shadow radius (pixels) at which blobs are detected: larger shadows are detected on an image
shrunk by an integer factor (the full resolution is only needed for the sub-pixel centres)."""

_THRESHOLD = 0.5
"""Blob threshold, as a fraction of the spheres' top-hat peak."""

_AREA_RANGE = (0.4, 1.6)
"""Blob area relative to one sphere's shadow above the threshold: below it a speck or a partly
hidden sphere, above it two merged shadows or a sphere on another structure."""

_MIN_AXIS_RATIO = 0.7
"""Minor / major axis of a blob's intensity moments; a sphere's shadow is nearly round."""


class Blobs(NamedTuple):
    """Blobs found in an image.

    Attributes:
        centre_rc: ``(M, 2)`` intensity-weighted centres ``(row, col)``, full-resolution pixels.
        area_ratio: ``(M,)`` area over one sphere shadow's expected area above the threshold.
        axis_ratio: ``(M,)`` minor over major axis of the intensity moments.
        single: ``(M,)`` bool, area and shape of one whole sphere's shadow.
        label_at: ``(N,)`` index of the blob covering each query point, -1 for none.
    """

    centre_rc: np.ndarray
    area_ratio: np.ndarray
    axis_ratio: np.ndarray
    single: np.ndarray
    label_at: np.ndarray


def detect_blobs(image: np.ndarray, shadow_radius_px: float, query_rc, *, n_reference: int) -> Blobs:
    """Find compact bright blobs of about a sphere shadow's size (OpenCV).

    Args:
        image: ``(rows, cols)`` ``-log`` image, float.
        shadow_radius_px: expected shadow radius, full-resolution pixels.
        query_rc: ``(N, 2)`` points (the predicted sphere centres): ``label_at`` says which blob
            covers each, and the threshold is set from the top-hat peaks near them.
        n_reference: the threshold is ``_THRESHOLD`` times the ``n_reference``-th highest of those
            peaks, i.e. relative to the spheres themselves, whatever their material and the
            spectrum (if fewer than ``n_reference`` spheres show, the calibration fails anyway).
    """
    query = np.asarray(query_rc, dtype=np.float64).reshape(-1, 2)
    factor = max(1, int(shadow_radius_px // _DETECT_RADIUS_PX))
    # Work on the box around the query points that holds their shadows and the top-hat kernel.
    pad = int(np.ceil(4 * shadow_radius_px)) + factor
    origin = np.clip(np.floor(query.min(axis=0)).astype(int) - pad, 0, None) if len(query) else np.zeros(2, int)
    hi = np.minimum(np.ceil(query.max(axis=0)).astype(int) + pad + 1, image.shape) if len(query) else np.zeros(2, int)
    origin = origin - origin % factor  # keep the shrunk grid aligned with the full one
    img = np.ascontiguousarray(image[origin[0] : hi[0], origin[1] : hi[1]], dtype=np.float32)
    query = query - origin
    rows, cols = img.shape
    if factor > 1:
        img = cv2.resize(img[: rows - rows % factor, : cols - cols % factor], (cols // factor, rows // factor),
                         interpolation=cv2.INTER_AREA)
    a = shadow_radius_px / factor  # shadow radius at the working scale
    img = cv2.GaussianBlur(img, (0, 0), sigmaX=0.25 * a)
    side = 2 * int(np.ceil(a)) + 3
    tophat = cv2.morphologyEx(img, cv2.MORPH_TOPHAT, np.ones((side, side), np.uint8))  # (h, w)

    # Working-scale coordinates of the query points and the top-hat peak near each.
    q = (query + 0.5) / factor - 0.5
    h, w = tophat.shape
    r_near = max(1, int(np.ceil(0.5 * a)))
    peaks = np.zeros(len(q))
    for i, (r, c) in enumerate(np.rint(q).astype(int)):
        r0, r1, c0, c1 = max(r - r_near, 0), min(r + r_near + 1, h), max(c - r_near, 0), min(c + r_near + 1, w)
        if r0 < r1 and c0 < c1:
            peaks[i] = float(tophat[r0:r1, c0:c1].max())
    order = np.sort(peaks)[::-1]
    reference = order[min(n_reference, len(order)) - 1] if len(order) else 0.0
    empty = Blobs(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, bool), np.full(len(q), -1))
    if not reference > 0 or h < 2 or w < 2:
        return empty
    thr = _THRESHOLD * reference
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats((tophat > thr).astype(np.uint8), connectivity=8)
    # One sphere's shadow above a fraction t of its peak: h0 sqrt(1 - d^2/a^2) > t h0.
    area_ref = np.pi * a * a * (1.0 - _THRESHOLD**2)
    centres, area_ratio, axis_ratio = [], [], []
    for k in range(1, n_lab):
        x0, y0, bw, bh, area = stats[k]
        crop = tophat[y0 : y0 + bh, x0 : x0 + bw] * (labels[y0 : y0 + bh, x0 : x0 + bw] == k)  # (bh, bw)
        # Intensity moments in NumPy: cv2.moments reads any (n, 2) array as a contour, not an image.
        rr, cc = np.mgrid[0:bh, 0:bw]
        mass = float(crop.sum())
        mr, mc = float((crop * rr).sum()) / mass, float((crop * cc).sum()) / mass
        dr, dc = rr - mr, cc - mc
        cov = np.array([[(crop * dr * dr).sum(), (crop * dr * dc).sum()], [0.0, (crop * dc * dc).sum()]]) / mass
        cov[1, 0] = cov[0, 1]
        minor, major = np.linalg.eigvalsh(cov)
        centres.append((y0 + mr, x0 + mc))
        area_ratio.append(area / area_ref)
        axis_ratio.append(np.sqrt(max(minor, 0.0) / major) if major > 0 else 0.0)
    if not centres:
        return empty
    centre_rc = (np.asarray(centres) + 0.5) * factor - 0.5 + origin
    area_ratio, axis_ratio = np.asarray(area_ratio), np.asarray(axis_ratio)
    single = (area_ratio >= _AREA_RANGE[0]) & (area_ratio <= _AREA_RANGE[1]) & (axis_ratio >= _MIN_AXIS_RATIO)
    qi = np.rint(q).astype(int)
    inside = (qi[:, 0] >= 0) & (qi[:, 0] < h) & (qi[:, 1] >= 0) & (qi[:, 1] < w)
    label_at = np.full(len(q), -1)
    label_at[inside] = labels[qi[inside, 0], qi[inside, 1]] - 1
    return Blobs(centre_rc, area_ratio, axis_ratio, single, label_at)


def match_blobs(predicted_rc, blob_rc, gate_px: float) -> np.ndarray:
    """Assign blobs to predicted centres (Hungarian, minimum total distance), gated.

    Returns:
        ``(N,)`` the blob index matched to each prediction, -1 where none lies within ``gate_px``.
    """
    pred = np.asarray(predicted_rc, dtype=np.float64).reshape(-1, 2)
    blobs = np.asarray(blob_rc, dtype=np.float64).reshape(-1, 2)
    out = np.full(len(pred), -1)
    if len(pred) == 0 or len(blobs) == 0:
        return out
    dist = np.linalg.norm(pred[:, None, :] - blobs[None, :, :], axis=2)  # (N, M)
    cost = np.where(dist <= gate_px, dist, 1e6 + dist)  # gated pairs are assigned only if nothing else fits
    rows, cols = linear_sum_assignment(cost)
    keep = dist[rows, cols] <= gate_px
    out[rows[keep]] = cols[keep]
    return out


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
        for i, k in zip(*np.nonzero(reach)):
            mask[i] &= np.hypot(rows[i][:, None] - o[k, 0], cols[i][None, :] - o[k, 1]) >= o_px[k]
    return Windows(c, rows, cols, mask, dr, dc)


def extract(image: np.ndarray, win: Windows) -> np.ndarray:
    """The image values of each window, ``(N, S, S)`` float64."""
    return np.asarray(image, dtype=np.float64)[win.rows[:, :, None], win.cols[:, None, :]]


class ShadowFit(NamedTuple):
    """The linear fit of each window (see :func:`fit_shadows`).

    Attributes:
        shift_rc: ``(N, 2)`` how far the measured shadow lies from the template, pixels.
        amplitude: ``(N,)`` measured shadow / template (the contrast per mm of chord).
        sigma_px: ``(N,)`` standard error of the shift (per axis, RMS of the two), pixels.
        misfit: ``(N,)`` RMS of the fit residual inside the shadow over the shadow's RMS.
        noise: ``(N,)`` the part of ``misfit`` that the window's noise explains.
    """

    shift_rc: np.ndarray
    amplitude: np.ndarray
    sigma_px: np.ndarray
    misfit: np.ndarray
    noise: np.ndarray


_FD_STEP_PX = 0.25
"""Step of the central differences of the template, pixels."""

TEMPLATE_OFFSETS = np.array([[0.0, 0.0], [_FD_STEP_PX, 0.0], [-_FD_STEP_PX, 0.0], [0.0, _FD_STEP_PX], [0.0, -_FD_STEP_PX]])
"""``(5, 2)`` pixel-coordinate offsets ``(row, col)`` at which :func:`fit_shadows` wants ``T``."""


def fit_shadows(values: np.ndarray, templates: np.ndarray, win: Windows) -> ShadowFit:
    """Fit ``values ~ quadratic background + a T + a dr dT/dr + a dc dT/dc`` in each window.

    A linear least-squares fit, batched over windows: the background is a quadratic in the pixel
    offsets, ``T`` the exact line-integral image of the sphere alone at the current pose estimate
    (so cone-beam offset and pixel sampling are in the template, not in the estimate), and the
    shift ``(dr, dc)`` of the measured shadow from ``T`` comes out linearly. The calibration
    re-renders ``T`` at each new pose, which makes this a Gauss-Newton iteration that converges
    on the shadow's true position. One refit leaves out pixels beyond 4 robust sigmas (edges of
    other structures crossing the window).

    Args:
        values: ``(N, S, S)`` measured ``-log`` values of the windows.
        templates: ``(5, N, S, S)``, ``T`` sampled at the pixel-coordinate offsets
            :data:`TEMPLATE_OFFSETS` (``T`` itself first; the others for central differences),
            e.g. from :func:`render_sphere_windows`.
        win: the windows.
    """
    n = values.shape[0]
    h = _FD_STEP_PX
    template = templates[0]
    # Shifting the shadow by +d moves its image to coordinates -d: dT/d(shift) = -dT/d(coord).
    t_r = -(templates[1] - templates[2]) / (2 * h)
    t_c = -(templates[3] - templates[4]) / (2 * h)
    scale = max(float(np.abs(win.dr).max()), 1.0)
    x, y = win.dr / scale, win.dc / scale
    design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, template, t_r, t_c], axis=-1)  # (N, S, S, 9)
    design = design.reshape(n, -1, 9)
    target = values.reshape(n, -1)
    mask = win.mask.reshape(n, -1).astype(np.float64)
    ridge = 1e-12 * np.eye(9)

    def solve(weight):
        xw_t = (design * weight[..., None]).transpose(0, 2, 1)  # (N, 9, P)
        gram = xw_t @ design  # (N, 9, 9)
        # A whisker of ridge keeps a window without a shadow (all-zero template) solvable.
        gram = gram + np.trace(gram, axis1=1, axis2=2)[:, None, None] * ridge
        coef = np.linalg.solve(gram, xw_t @ target[..., None])  # (N, 9, 1)
        return gram, coef[..., 0], target - (design @ coef)[..., 0]

    # Pass 1, unweighted. Pass 2 weights each pixel by the inverse variance of the -log of Poisson
    # counts, exp(-fitted value) up to a constant, and leaves out pixels beyond 4 robust sigmas.
    _, _, res = solve(mask)
    fitted = target - res
    weight = np.exp(-(fitted - fitted.max(axis=1, keepdims=True)))
    norm_res = np.sqrt(weight) * np.abs(res)
    # Robust sigma: the median of |residual| over each window's mask (one sort for all windows).
    count = mask.sum(axis=1).astype(int)
    ranked = np.sort(np.where(mask > 0, norm_res, np.inf), axis=1)
    sig = 1.4826 * np.take_along_axis(ranked, np.maximum(count - 1, 0)[:, None] // 2, axis=1)[:, 0]  # (N,)
    mask = mask * (norm_res <= 4.0 * sig[:, None] + 1e-12 * (np.abs(target).max() + 1.0))
    gram, coef, res = solve(mask * weight)
    dof = np.maximum(mask.sum(axis=1) - 9, 1.0)
    rms_w = np.sqrt((mask * weight * res**2).sum(axis=1) / dof)  # noise at unit weight
    rms = np.sqrt((mask * res**2).sum(axis=1) / dof)
    amp = coef[:, 6]
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = coef[:, 7:9] / amp[:, None]
        cov = np.linalg.inv(gram)
        sigma = rms_w * np.sqrt(0.5 * (cov[:, 7, 7] + cov[:, 8, 8])) / np.abs(amp)
        inside = (template.reshape(n, -1) > 0) * mask
        power = (inside * (amp[:, None] * template.reshape(n, -1)) ** 2).sum(axis=1)
        misfit = np.sqrt((inside * res**2).sum(axis=1) / power)
        noise = rms * np.sqrt(inside.sum(axis=1) / power)
    bad = ~(amp > 0) | (mask.sum(axis=1) < 3 * 9) | ~((template.reshape(n, -1) * mask).sum(axis=1) > 0)
    shift[bad], sigma[bad], misfit[bad] = np.nan, np.inf, np.inf
    return ShadowFit(shift, amp, sigma, misfit, noise)


def render_sphere_windows(
    geom: ConeBeamGeometry, centres_mm, radius_mm: float, win: Windows, offsets_rc=TEMPLATE_OFFSETS, view: int = 0
) -> np.ndarray:
    """Exact line integrals (chord lengths, mm) of each sphere alone over its window.

    Sphere ``i`` is rendered in window ``i`` only: ``2 sqrt(R^2 - d^2)`` for each pixel's ray, ``d``
    the ray's distance to the centre, sampled at the pixel coordinates shifted by each of
    ``offsets_rc`` ``(K, 2)``. Returns ``(K, N, S, S)``.
    """
    rows, cols = geom.det_shape
    s, d0, u, v = geom.src[view], geom.det[view], geom.u[view], geom.v[view]
    c = np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3)
    off = np.asarray(offsets_rc, dtype=np.float64).reshape(-1, 2)
    pr = win.rows[None] + off[:, 0, None, None] - (rows - 1) / 2.0  # (K, N, S)
    pc = win.cols[None] + off[:, 1, None, None] - (cols - 1) / 2.0
    w = c - s  # (N, 3) source to centre
    # Ray through a pixel: e = (d0 - s) + pr v + pc u; d^2 = |w|^2 - (e.w)^2 / |e|^2, all by dot products.
    e0, ev, eu = w @ (d0 - s), w @ v, w @ u  # (N,) each
    ew = e0[:, None, None] + pr[..., :, None] * ev[:, None, None] + pc[..., None, :] * eu[:, None, None]
    a0, vv, uu, uv = (d0 - s) @ (d0 - s), v @ v, u @ u, u @ v
    av, au = (d0 - s) @ v, (d0 - s) @ u
    pr2, pc2 = pr[..., :, None], pc[..., None, :]
    ee = a0 + pr2**2 * vv + pc2**2 * uu + 2 * (pr2 * av + pc2 * au + pr2 * pc2 * uv)  # (K, N, S, S)
    d2 = np.einsum("nk,nk->n", w, w)[:, None, None] - ew**2 / ee
    return 2.0 * np.sqrt(np.clip(radius_mm**2 - d2, 0.0, None))
