"""Finding the calibration spheres' shadows in a ``-log`` image and measuring their centres.

Three steps, each usable alone:

* :func:`detect_blobs` -- OpenCV: a determinant-of-Hessian blob response at the spheres' scale
  (the spheres are the strongest *compact* absorbers; steps, ramps and ridges of the holder body,
  plates and smooth backgrounds give almost none), a threshold relative to the spheres' own
  response, connected components, and response-weighted moments (centre, area, axis ratio).
* :func:`match_blobs` -- Hungarian assignment of blobs to the predicted sphere centres with a
  gating distance, so that a missing or an extra blob changes nothing else.
* :func:`fit_shadows` -- the sub-pixel estimate at full resolution: a linear least-squares fit
  of a quadratic background plus the exact image of the sphere at the current pose estimate
  (:func:`render_spheres`: each pixel the mean over sub-rays across its area, as a detector
  integrates) and its derivatives, whose coefficients give the shadow's
  shift from where the estimate puts it. The template carries the cone-beam offset between a
  shadow's centre and the projection of the sphere's centre, so nothing is left to correct.

Pixel coordinates are detector ``(row, col)``, pixel centres at integers.
"""

from __future__ import annotations

import statistics
from typing import NamedTuple

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.optimize import linear_sum_assignment

from ctgym.geometry import ConeBeamGeometry
from ctgym.samples.chords import detector_chords

__all__ = [
    "Blobs",
    "ShadowFit",
    "Windows",
    "blob_response",
    "detect_blobs",
    "extract",
    "fit_shadows",
    "make_windows",
    "match_blobs",
    "render_body",
    "render_spheres",
    "render_windows",
    "window_noise",
]

_DETECT_RADIUS_PX = 6.0
"""Shadow radius (pixels) at which blobs are detected: larger shadows are detected on an image
shrunk by an integer factor (the full resolution is only needed for the sub-pixel centres)."""

_THRESHOLD = 0.5
"""Blob threshold, as a fraction of the spheres' peak response."""

_AREA_RANGE = (0.4, 1.6)
"""Blob area relative to the median blob at a predicted sphere: below it a speck or a partly hidden
sphere, above it two merged shadows or a sphere on another structure."""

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


def detect_blobs(
    image: np.ndarray, shadow_radius_px: float, query_rc, *, n_reference: int, search_px: float | None = None
) -> Blobs:
    """Find compact bright blobs of about a sphere shadow's size (OpenCV).

    Args:
        image: ``(rows, cols)`` ``-log`` image, float.
        shadow_radius_px: expected shadow radius, full-resolution pixels.
        query_rc: ``(N, 2)`` points (the predicted sphere centres): ``label_at`` says which blob
            covers each, and the threshold is set from the response peaks near them.
        n_reference: the threshold is ``_THRESHOLD`` times the ``n_reference``-th highest of those
            peaks, i.e. relative to the spheres themselves, whatever their material and the
            spectrum (if fewer than ``n_reference`` spheres show, the calibration fails anyway).
        search_px: how far from a query point its peak is looked for (full-resolution pixels;
            the matching gate), default half the shadow radius.
    """
    query = np.asarray(query_rc, dtype=np.float64).reshape(-1, 2)
    factor = max(1, int(shadow_radius_px // _DETECT_RADIUS_PX))
    # Work on the box around the query points that holds their shadows and the filters' reach.
    pad = int(np.ceil(4 * shadow_radius_px)) + factor
    origin = np.clip(np.floor(query.min(axis=0)).astype(int) - pad, 0, None) if len(query) else np.zeros(2, int)
    hi = np.minimum(np.ceil(query.max(axis=0)).astype(int) + pad + 1, image.shape) if len(query) else np.zeros(2, int)
    origin = origin - origin % factor  # keep the shrunk grid aligned with the full one
    img = np.ascontiguousarray(image[origin[0] : hi[0], origin[1] : hi[1]], dtype=np.float32)
    query = query - origin
    rows, cols = img.shape
    if factor > 1:
        img = cv2.resize(
            img[: rows - rows % factor, : cols - cols % factor],
            (cols // factor, rows // factor),
            interpolation=cv2.INTER_AREA,
        )
    a = shadow_radius_px / factor  # shadow radius at the working scale
    response = blob_response(img, a)  # (h, w)

    # Working-scale coordinates of the query points and the response peak near each.
    q = (query + 0.5) / factor - 0.5
    h, w = response.shape
    r_near = max(1, int(np.ceil((0.5 * shadow_radius_px if search_px is None else search_px) / factor)))
    peaks = np.zeros(len(q))
    for i, (r, c) in enumerate(np.rint(q).astype(int)):
        r0, r1, c0, c1 = max(r - r_near, 0), min(r + r_near + 1, h), max(c - r_near, 0), min(c + r_near + 1, w)
        if r0 < r1 and c0 < c1:
            peaks[i] = float(response[r0:r1, c0:c1].max())
    order = np.sort(peaks)[::-1]
    reference = order[min(n_reference, len(order)) - 1] if len(order) else 0.0
    empty = Blobs(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, bool), np.full(len(q), -1))
    if not reference > 0 or h < 2 or w < 2:
        return empty
    thr = _THRESHOLD * reference
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats((response > thr).astype(np.uint8), connectivity=8)
    qi = np.rint(q).astype(int)
    inside = (qi[:, 0] >= 0) & (qi[:, 0] < h) & (qi[:, 1] >= 0) & (qi[:, 1] < w)
    label_at = np.full(len(q), -1)
    label_at[inside] = labels[qi[inside, 0], qi[inside, 1]] - 1
    # A single sphere's blob: the median area of the blobs that cover the predicted centres.
    at_query = np.unique(label_at[label_at >= 0])
    if len(at_query) == 0:
        return empty
    area_ref = float(statistics.median(stats[at_query + 1, cv2.CC_STAT_AREA].tolist()))
    # Response-weighted moments of every component at once (bincount over the labels).
    if n_lab <= 1:
        return empty
    pix = np.flatnonzero(labels)  # the components' pixels, in raster order
    lab = labels.ravel()[pix]
    wgt = response.ravel()[pix].astype(np.float64)
    rr, cc = (a.astype(np.float64) for a in np.divmod(pix, w))

    def moment(x):
        return np.bincount(lab, weights=wgt * x, minlength=n_lab)[1:]

    mass = moment(1.0)
    mr, mc = moment(rr) / mass, moment(cc) / mass
    crr = moment(rr**2) / mass - mr**2
    ccc = moment(cc**2) / mass - mc**2
    crc = moment(rr * cc) / mass - mr * mc
    # eigenvalues of [[crr, crc], [crc, ccc]]
    mean, dev = 0.5 * (crr + ccc), np.sqrt(np.maximum(0.25 * (crr - ccc) ** 2 + crc**2, 0.0))
    minor, major = mean - dev, mean + dev
    centres = np.stack([mr, mc], axis=1)
    area_ratio = stats[1:, cv2.CC_STAT_AREA] / area_ref
    axis_ratio = np.where(major > 0, np.sqrt(np.maximum(minor, 0.0) / np.where(major > 0, major, 1.0)), 0.0)
    centre_rc = (centres + 0.5) * factor - 0.5 + origin
    single = (area_ratio >= _AREA_RANGE[0]) & (area_ratio <= _AREA_RANGE[1]) & (axis_ratio >= _MIN_AXIS_RATIO)
    return Blobs(centre_rc, area_ratio, axis_ratio, single, label_at)


def blob_response(image: np.ndarray, radius_px: float) -> np.ndarray:
    """Bright-blob response: ``sqrt(det H)`` of the image smoothed at a blob's scale, where both
    principal curvatures are negative (a local cap), else 0. OpenCV Gaussian and Sobel filters.

    The determinant of the Hessian is large for compact blobs and near zero on steps, ramps and
    thin ridges (one principal curvature vanishes), so the faces, rims and silhouettes of the
    holder body and of the sample do not show; its square root keeps the units of the image.

    Args:
        image: ``(h, w)`` float32.
        radius_px: the blobs' radius in pixels of ``image``; the smoothing scale is half of it.
    """
    smooth = cv2.GaussianBlur(image, (0, 0), sigmaX=0.5 * radius_px)
    l_rr = cv2.Sobel(smooth, cv2.CV_32F, 0, 2, ksize=3)
    l_cc = cv2.Sobel(smooth, cv2.CV_32F, 2, 0, ksize=3)
    l_rc = cv2.Sobel(smooth, cv2.CV_32F, 1, 1, ksize=3)
    det = l_rr * l_cc - l_rc * l_rc  # float32
    det[~((l_rr < 0) & (l_cc < 0) & (det > 0))] = 0.0  # not a cap (both curvatures negative)
    return np.sqrt(det, out=det)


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
        for i, k in zip(*np.nonzero(reach), strict=True):
            mask[i] &= np.hypot(rows[i][:, None] - o[k, 0], cols[i][None, :] - o[k, 1]) >= o_px[k]
    return Windows(c, rows, cols, mask, dr, dc)


def extract(image: np.ndarray, win: Windows) -> np.ndarray:
    """The image values of each window, ``(N, S, S)`` float64."""
    return np.asarray(image, dtype=np.float64)[win.rows[:, :, None], win.cols[:, None, :]]


class ShadowFit(NamedTuple):
    """The linear fit of each window (see :func:`fit_shadows`).

    Attributes:
        shift_rc: ``(N, 2)`` how far the measured shadow lies from the template, pixels.
        amplitude: ``(N,)`` the shadow's mean contrast per mm of sphere chord.
        sigma_px: ``(N,)`` standard error of the shift (per axis, RMS of the two), pixels.
        misfit: ``(N,)`` RMS of the fit residual inside the shadow over the shadow's RMS (kept
            pixels only).
        noise: ``(N,)`` the part of ``misfit`` that the window's noise explains.
        kept: ``(N,)`` fraction of the shadow's pixels the model explains (the rest was left out).
        rss: ``(N,)`` sum of squared residuals of the first, unweighted fit over the whole window
            (comparable between templates, as nothing is left out yet).
    """

    shift_rc: np.ndarray
    amplitude: np.ndarray
    sigma_px: np.ndarray
    misfit: np.ndarray
    noise: np.ndarray
    kept: np.ndarray
    rss: np.ndarray


TEMPLATE_SUBPIXELS = 4
"""A template pixel is the mean of the sphere's chords over ``TEMPLATE_SUBPIXELS`` x
``TEMPLATE_SUBPIXELS`` sub-rays at the centres of a regular grid over the pixel: a detector pixel
integrates over its area (the simulation's ``ctgym.ct.physics.SPHERE_SUBPIXELS`` grid), and a
point-sampled template of the sphere's steep rim misplaces its shadow by about 0.03 px."""

_FD_STEP_PX = 1.0 / TEMPLATE_SUBPIXELS
"""Step of the central differences of the template, pixels: one sub-ray, so the shifted
templates are block means of the same fine grid."""

TEMPLATE_OFFSETS = np.array(
    [[0.0, 0.0], [_FD_STEP_PX, 0.0], [-_FD_STEP_PX, 0.0], [0.0, _FD_STEP_PX], [0.0, -_FD_STEP_PX]]
)
"""``(5, 2)`` pixel-coordinate offsets ``(row, col)`` at which :func:`fit_shadows` wants ``T``."""


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median of each row of ``values`` ``(N, P)`` over ``mask`` (one sort for all rows); NaN if empty."""
    count = mask.sum(axis=1)
    ranked = np.sort(np.where(mask, values, np.inf), axis=1)
    row = np.arange(len(ranked))
    mid = 0.5 * (ranked[row, np.maximum(count - 1, 0) // 2] + ranked[row, np.maximum(count, 1) // 2])
    return np.where(count > 0, mid, np.nan)


def window_noise(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each window's pixel noise (std), blind to sparse structure: the MAD of the 4-neighbour
    Laplacian (of a fit residual, so that only noise and the odd unexplained edge are left).

    Edges touch a minority of pixels, so the median ignores them; for white noise of std ``s`` the
    Laplacian ``v - mean(4 neighbours)`` has std ``s sqrt(1.25)``.
    ``values``, ``mask``: ``(N, S, S)``. Returns ``(N,)``.
    """
    v = values
    lap = v[:, 1:-1, 1:-1] - 0.25 * (v[:, :-2, 1:-1] + v[:, 2:, 1:-1] + v[:, 1:-1, :-2] + v[:, 1:-1, 2:])
    m = mask[:, 1:-1, 1:-1] & mask[:, :-2, 1:-1] & mask[:, 2:, 1:-1] & mask[:, 1:-1, :-2] & mask[:, 1:-1, 2:]
    n = len(v)
    lap, m = lap.reshape(n, -1), m.reshape(n, -1)
    med = _masked_median(lap, m)
    return 1.4826 * _masked_median(np.abs(lap - med[:, None]), m) / np.sqrt(1.25)


_REJECT_SIGMAS = 4.0
"""A pixel whose fit residual exceeds this many noise sigmas is left out (an unmodelled edge)."""

_REJECT_FLOOR = 0.02
"""... or this fraction of the shadow's peak, whichever is larger (model error of noise-free data)."""


def fit_shadows(
    values: np.ndarray,
    templates: np.ndarray,
    win: Windows,
    body=None,
    slack_px: float = 0.0,
    passes: int = 2,
    shadow=None,
) -> ShadowFit:
    """Fit ``values ~ background + a T + a dr dT/dr + a dc dT/dc`` in each window.

    A linear least-squares fit, batched over windows: ``T`` is the exact line-integral image of
    the sphere alone at the current pose estimate (so cone-beam offset and pixel sampling are in
    the template, not in the estimate), and the shift ``(dr, dc)`` of the measured shadow from
    ``T`` comes out linearly. The calibration re-renders ``T`` at each new pose, which makes this
    a Gauss-Newton iteration that converges on the shadow's true position.

    The background is a quadratic in the pixel offsets plus, for each material of the known holder
    body, its chord image ``B`` and ``dB/dr``, ``dB/dc`` (each with its own coefficient: edges of
    the body need not move exactly with the shadow), so the faces and rims of the body that cross
    a window are explained, not mistaken for the sphere, and ``B^2`` for the body's beam
    hardening. The shadow is ``T (a + b B + c T)`` (beam hardening to second order: the sphere's
    contrast drops behind more body). A first pass finds ``a, b, c``; the second fits the shift
    with the columns ``(a + b B + 2 c T) dT/dr`` and ``... dT/dc``, the derivative of that shadow,
    whose coefficients are the shift in pixels. Pixels are weighted as the ``-log`` of Poisson
    counts (``exp(-value)``), and pixels
    the model cannot explain (residual beyond ``_REJECT_SIGMAS`` noise sigmas or ``_REJECT_FLOOR``
    of the shadow's peak: the edge of an unknown sample or absorber) are left out, three times.

    Args:
        values: ``(N, S, S)`` measured ``-log`` values of the windows.
        templates: ``(5, N, S, S)``, ``T`` sampled at the pixel-coordinate offsets
            :data:`TEMPLATE_OFFSETS` (``T`` itself first; the others for central differences),
            as :func:`render_windows` makes them.
        win: the windows.
        body: ``(M, 3, N, S, S)`` the body's chord images and their row / column derivatives, or
            ``None``.
        slack_px: how far the templates may still sit off the shadows (the pose is converging):
            a pixel's residual up to ``2 slack |grad aT|`` is then not taken for an unmodelled
            edge, or the rim -- where the position information is -- would be cut.
        passes: refits that leave out unexplained pixels (0: none; ``rss`` does not depend on it).
        shadow: ``(G, dG/dT)``, each ``(N, S, S)``: the sphere's exact polychromatic shadow and its
            slope per mm of chord (:func:`ctgym.calibration.hardening.exact_shadow`). The shadow
            is then ``a G`` and its shift columns ``dG/dT dT/dr``, ``... dT/dc``, one fit (their
            coefficients are ``a`` times the shift), instead of the second-order model above.
    """
    n = values.shape[0]
    h = _FD_STEP_PX
    t = templates[0]
    # Shifting the shadow by +d moves its image to coordinates -d: dT/d(shift) = -dT/d(coord).
    t_r = -(templates[1] - templates[2]) / (2 * h)
    t_c = -(templates[3] - templates[4]) / (2 * h)
    scale = max(float(np.abs(win.dr).max()), 1.0)
    x, y = win.dr / scale, win.dc / scale
    background = [np.ones_like(x), x, y, x * x, x * y, y * y]
    total = np.zeros_like(t)
    if body is not None and len(body):
        for b in body:  # (3, N, S, S) per material: value, d/d row, d/d col
            background += [b[0], b[1], b[2]]
        total = body[:, 0].sum(axis=0)
        background.append(total * total)
        sphere = [t, total * t, t * t]  # the shadow: T (a + b B + c T), beam hardening to second order
    else:
        sphere = [t, t * t]
    if shadow is not None:
        sphere = [shadow[0]]  # the exact shadow a G
    n_bg, n_sp = len(background), len(sphere)
    target = values.reshape(n, -1)
    mask0 = win.mask.reshape(n, -1)
    inside0 = (t.reshape(n, -1) > 0) & mask0

    def flat(cols):
        return np.stack(cols, axis=-1).reshape(n, target.shape[1], len(cols))

    if shadow is not None:
        # The exact shadow a G and its exact derivative a dG/dT dT: one fit, whose shift
        # coefficients are a times the shift.
        design = flat(background + sphere + [shadow[1] * t_r, shadow[1] * t_c])
        coef, res, gram = _weighted_lsq(design, target, mask0)
        a = coef[:, n_bg : n_bg + n_sp]
        slope = a[:, 0, None, None] * shadow[1]
        fitted_shadow = a[:, 0, None, None] * shadow[0]
        unit = a[:, 0]  # the shift columns' scale
    else:
        # Pass A: the shadow's profile coefficients, with plain template derivatives for the shift.
        coef, _, _ = _weighted_lsq(flat(background + sphere + [t_r, t_c]), target, mask0)
        a = coef[:, n_bg : n_bg + n_sp]
        # d(value)/d(chord) of the shadow at each pixel: the slope its shift derivative carries.
        slope = a[:, 0, None, None] + 2 * a[:, -1, None, None] * t
        if n_sp == 3:
            slope = slope + a[:, 1, None, None] * total
        fitted_shadow = t * (slope - a[:, -1, None, None] * t)  # the fitted shadow, T (a + b B + c T)
        # Pass B: shift columns slope * dT, whose coefficients are the shift itself, in pixels.
        design = flat(background + sphere + [slope * t_r, slope * t_c])
        coef, res, gram = _weighted_lsq(design, target, mask0)
        unit = np.ones(n)
    shadow = fitted_shadow
    with np.errstate(divide="ignore", invalid="ignore"):
        amp = (shadow * (t > 0)).sum(axis=(1, 2)) / t.sum(axis=(1, 2))  # mean contrast per mm of chord
    rss = (mask0 * res**2).sum(axis=1)
    # The noise from the first residual: the fit took out the shadow and the body, leaving noise
    # and whatever it cannot explain, which the Laplacian's median ignores.
    noise = window_noise(res.reshape(values.shape), win.mask)  # (N,)
    fitted = target - res
    weight = np.exp(-np.clip(fitted - fitted.max(axis=1, keepdims=True), -30.0, 0.0))
    weight /= np.maximum(
        (weight * mask0).sum(axis=1, keepdims=True) / np.maximum(mask0.sum(axis=1, keepdims=True), 1), 1e-300
    )
    peak = np.abs(shadow).reshape(n, -1).max(axis=1)
    grad = (np.abs(slope) * np.hypot(t_r, t_c)).reshape(n, -1)
    keep = mask0
    tol = np.maximum(_REJECT_SIGMAS * noise, _REJECT_FLOOR * peak)[:, None] + 2.0 * slack_px * grad
    for k in range(passes):
        new_keep = mask0 & (np.sqrt(weight) * np.abs(res) <= tol)
        # Windows whose kept pixels did not change since the last weighted fit would fit the same.
        redo = np.ones(n, bool) if k == 0 else np.any(new_keep != keep, axis=1)
        if not redo.any():
            break
        keep = new_keep
        if redo.all():
            coef, res, gram = _weighted_lsq(design, target, keep * weight)
        else:
            coef[redo], res[redo], gram[redo] = _weighted_lsq(design[redo], target[redo], keep[redo] * weight[redo])
    n_par = design.shape[2]
    dof = np.maximum(keep.sum(axis=1) - n_par, 1.0)
    rms_w = np.sqrt((keep * weight * res**2).sum(axis=1) / dof)  # residual at unit weight
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = coef[:, -2:] / unit[:, None]
        cov = np.linalg.inv(gram)
        sigma = rms_w * np.sqrt(0.5 * (cov[:, -2, -2] + cov[:, -1, -1])) / np.abs(unit)
        inside = inside0 & keep
        power = (inside * shadow.reshape(n, -1) ** 2).sum(axis=1)
        misfit = np.sqrt((inside * res**2).sum(axis=1) / power)
        expected = noise * np.sqrt(inside.sum(axis=1) / power)
        kept = inside.sum(axis=1) / inside0.sum(axis=1)
    bad = ~(amp > 0) | (keep.sum(axis=1) < 3 * n_par) | ~(inside0.sum(axis=1) > 0) | ~np.isfinite(sigma)
    shift[bad], sigma[bad], misfit[bad], kept[bad] = np.nan, np.inf, np.inf, 0.0
    return ShadowFit(shift, amp, sigma, misfit, expected, kept, rss)


def _weighted_lsq(design: np.ndarray, target: np.ndarray, weight: np.ndarray):
    """Batched weighted least squares with unit-RMS column scaling.

    Args:
        design: ``(N, P, Q)``; target: ``(N, P)``; weight: ``(N, P)`` (0 leaves a pixel out).

    Returns:
        ``(coef (N, Q), residual (N, P), gram (N, Q, Q))``, ``gram`` in the columns' own units
        (its inverse is the coefficients' covariance per unit residual variance).
    """
    _n, _, q = design.shape
    w = np.asarray(weight, dtype=np.float64)
    xw = design * w[..., None]  # (N, P, Q)
    gram0 = xw.transpose(0, 2, 1) @ design  # (N, Q, Q) in the columns' own units
    rhs = xw.transpose(0, 2, 1) @ target[..., None]  # (N, Q, 1)
    # Columns scaled to unit weighted RMS (B^2 reaches 10^3 mm^2, the constant is 1): the Jacobi
    # scaling of the normal equations, the same as scaling the design's columns.
    diag = gram0.reshape(_n, -1)[:, :: q + 1].copy()  # (N, Q) the diagonals
    empty = ~(diag > 0)
    diag[empty] = 1.0
    sc = 1.0 / np.sqrt(diag)  # (N, Q)
    sc[empty] = 0.0
    gram = gram0 * sc[:, :, None] * sc[:, None, :]
    # A whisker of ridge keeps a window with an empty column (no body, no shadow) solvable.
    gram.reshape(_n, -1)[:, :: q + 1] += 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None]
    coef = np.linalg.solve(gram, sc[..., None] * rhs)[..., 0] * sc  # (N, Q) in the columns' units
    res = target - (design @ coef[..., None])[..., 0]
    inv_sc = np.sqrt(diag)  # 1 / sc; empty columns get a unit diagonal
    return coef, res, gram * inv_sc[:, :, None] * inv_sc[:, None, :]


def _fine_sphere_chords(
    geom: ConeBeamGeometry, centres_mm, radius_mm: float, rows, cols, n: int, view: int = 0, scale: float = 2.0
):
    """Chords ``(N, F_r, F_c)`` (times ``scale / 2``) of sphere ``i`` along window ``i``'s fine
    grid of sub-rays.

    ``rows``, ``cols``: ``(N, S_r)``, ``(N, S_c)`` consecutive pixel indices; the fine grid has
    ``n`` sub-rays per pixel at offsets ``(k + 0.5) / n - 0.5`` and one more sub-ray before and
    after, ``F = n S + 2`` (see :func:`_sphere_grid_chords`).
    """
    rows_n, cols_n = geom.det_shape
    k_r = (np.arange(n * rows.shape[1] + 2) - 0.5) / n - 0.5  # (F_r,) fine offsets from the first pixel's centre
    k_c = (np.arange(n * cols.shape[1] + 2) - 0.5) / n - 0.5
    a = rows[:, :1] - (rows_n - 1) / 2.0 + k_r  # (N, F_r) row coordinate of each fine sample
    b = cols[:, :1] - (cols_n - 1) / 2.0 + k_c  # (N, F_c)
    return _sphere_grid_chords(geom, centres_mm, radius_mm, a, b, view, scale)


def _sphere_grid_chords(
    geom: ConeBeamGeometry, centres_mm, radius_mm: float, a, b, view: int = 0, scale: float = 2.0
) -> np.ndarray:
    """Chords ``(P, A, B)`` (times ``scale / 2``: half-chords for 1) of sphere ``p``
    (``centres_mm`` ``(P, 3)``) along the rays through the detector points at row coordinate
    ``a[p, i]`` and column coordinate ``b[p, j]`` (``a`` ``(P, A)``, ``b`` ``(P, B)``, pixels from
    the detector centre).

    The ray through detector point ``det + b u + a v`` runs along ``D + b u + a v`` (``D`` from
    the source to the detector centre), so the distance of the centre from it is computed from
    a few separable terms, without building the ``(P, A, B, 3)`` rays (in place: the grids are
    large).
    """
    s, d0, u, v = geom.src[view], geom.det[view], geom.u[view], geom.v[view]
    dd = d0 - s
    w = np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3) - s  # (P, 3)
    # e = D + a v + b u: e.w and |e|^2 as sums of row terms, column terms and the a b cross term
    ew = (w @ dd)[:, None, None] + (a * (w @ v)[:, None])[:, :, None] + (b * (w @ u)[:, None])[:, None, :]  # (P, A, B)
    ee = dd @ dd + (2 * (dd @ v) * a + (v @ v) * a * a)[:, :, None] + (2 * (dd @ u) * b + (u @ u) * b * b)[:, None, :]
    ee += 2 * (u @ v) * a[:, :, None] * b[:, None, :]  # (P, A, B)
    ew *= ew
    ew /= ee
    d2 = np.subtract((w * w).sum(axis=1)[:, None, None], ew, out=ew)  # squared distance from the centre
    chord = np.subtract(radius_mm**2, d2, out=ew)
    np.maximum(chord, 0.0, out=chord)
    np.sqrt(chord, out=chord)
    if scale != 1.0:
        chord *= scale
    return chord


_SPARE_PX = 0.5 + 0.5 / TEMPLATE_SUBPIXELS
"""How far from a pixel's centre the sub-rays of its shifted templates reach (the outermost
sub-ray, 0.5 - 0.5 / n, plus one step :data:`_FD_STEP_PX`), pixels."""


def _shadow_extent(geom: ConeBeamGeometry, centres_mm, radius_mm: float, view: int = 0):
    """``(rows_lo, rows_hi, cols_lo, cols_hi)``, each a list of ``N`` floats: the detector rows
    and columns (pixel indices, fractional) between which each sphere's shadow lies, or ``None``
    if a shadow is not a bounded ellipse ahead of the source.

    The rays ``r = D + a v + b u`` that meet a sphere at ``w`` from the source are those with
    ``Q(a, b) = (r . w)^2 - (|w|^2 - R^2) |r|^2 >= 0`` (and ``r . w > 0``): an ellipse where the
    quadratic part of ``Q`` is negative definite. At its extreme rows ``dQ/db = 0``: eliminating
    ``b`` leaves a quadratic in ``a`` whose roots are the extreme rows; likewise for columns.
    (Python floats: a few spheres, where NumPy's per-call cost would dominate.)
    """
    s = geom.src[view]
    dd, u, v = (x.tolist() for x in (geom.det[view] - s, geom.u[view], geom.v[view]))

    def dot(x, y):
        return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]

    uu, vv, uv, du, dv, d2 = dot(u, u), dot(v, v), dot(u, v), dot(dd, u), dot(dd, v), dot(dd, dd)
    normal = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])  # u x v
    d_n = dot(dd, normal)
    rows_n, cols_n = geom.det_shape
    r0, c0 = (rows_n - 1) / 2.0, (cols_n - 1) / 2.0
    out = ([], [], [], [])
    for w in (np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3) - s).tolist():
        k = dot(w, w) - radius_mm**2
        w0, wv, wu = dot(w, dd), dot(w, v), dot(w, u)  # r . w = w0 + a wv + b wu
        # Q = qaa a^2 + 2 qab a b + qbb b^2 + 2 qa a + 2 qb b + q0
        qaa, qbb, qab = wv * wv - k * vv, wu * wu - k * uu, wv * wu - k * uv
        qa, qb, q0 = w0 * wv - k * dv, w0 * wu - k * du, w0 * w0 - k * d2
        det2 = qab * qab - qaa * qbb  # < 0 for an ellipse
        if not (det2 < 0 and qaa < 0 and dot(w, normal) * d_n > 0):
            return None
        for own, other, other_sq, centre, lo, hi in (
            (qa, qb, qbb, r0, out[0], out[1]),
            (qb, qa, qaa, c0, out[2], out[3]),
        ):
            lin = qab * other - other_sq * own  # the extremes: roots of det2 x^2 + 2 lin x + const
            disc = lin * lin - det2 * (other * other - other_sq * q0)
            if not disc >= 0:
                return None
            sq = disc**0.5
            lo.append((-lin + sq) / det2 + centre)  # det2 < 0: the lower root first
            hi.append((-lin - sq) / det2 + centre)
    return out


def _block_sums(fine: np.ndarray, n: int, s: int, axis: int, start: int) -> np.ndarray:
    """Sums over ``s`` consecutive blocks of ``n`` fine samples along ``axis`` (``-2`` or ``-1``),
    the first block starting at sample ``start``: ``n`` strided slices added."""
    idx = [slice(None)] * fine.ndim
    idx[axis] = slice(start, start + n * s, n)
    out = fine[tuple(idx)].copy()
    for j in range(1, n):
        idx[axis] = slice(start + j, start + j + n * s, n)
        out += fine[tuple(idx)]
    return out


def _shifted(sums: np.ndarray, fine: np.ndarray, n: int, s: int, axis: int, step: int) -> np.ndarray:
    """The block sums of :func:`_block_sums` (from sample 1) moved by ``step`` (``+1`` or ``-1``)
    fine samples: each block loses the sample it leaves and gains the one it reaches."""
    idx = [slice(None)] * fine.ndim
    first, last = 1, n  # the first and the last sample of block 0
    drop, gain = (first, last + 1) if step > 0 else (last, first - 1)
    idx[axis] = slice(drop, drop + n * s, n)
    out = sums - fine[tuple(idx)]
    idx[axis] = slice(gain, gain + n * s, n)
    out += fine[tuple(idx)]
    return out


def _template_means(fine: np.ndarray, n: int, out: np.ndarray, scale: float = 1.0) -> None:
    """The templates at :data:`TEMPLATE_OFFSETS` as pixel means of the fine grid ``(N, F_r, F_c)``
    (``F = n s + 2``, one spare sample each side) times ``scale``, written into ``out``
    ``(5, N, s_r, s_c)``: block sums along the rows at offsets 0, +1 and -1 fine samples, then
    along the columns."""
    s_r, s_c = out.shape[-2:]
    rows0 = _block_sums(fine, n, s_r, -2, 1)  # (N, s_r, F_c)
    by_row = (rows0, _shifted(rows0, fine, n, s_r, -2, 1), _shifted(rows0, fine, n, s_r, -2, -1))
    cols0 = [_block_sums(r, n, s_c, -1, 1) for r in by_row]  # (N, s_r, s_c) each: row offsets 0, +h, -h
    out[0], out[1], out[2] = cols0
    out[3] = _shifted(cols0[0], by_row[0], n, s_c, -1, 1)
    out[4] = _shifted(cols0[0], by_row[0], n, s_c, -1, -1)
    out *= scale / (n * n)


_RIM_TOL_MM = 0.05
"""A body pixel whose central path departs from the mean of its 4 neighbours' by more than this
(mm) is near a rim or an edge: it is averaged over sub-rays; others take the central value. For a
smooth path that departure ``l`` is a quarter of its Laplacian, and the 2 x 2 sub-rays' mean
differs from the central value by about ``l / 8``: under 0.006 mm of POM here (2e-4 of ``-log``,
a smooth term the fit's free body coefficients absorb). A rim departs by millimetres. At 0.01
mm the disc's gently curved chord was flagged over a third of the pixels, for nothing."""


_BODY_SUBPIXELS = 2
"""Sub-rays per pixel side of the body's rims: a quarter of the spheres' (the body is background:
its rims need not be placed to a hundredth of a pixel, and cost a third of the calibration at 4)."""


def _pixel_mean_chords(shapes, geom: ConeBeamGeometry, view: int, pr, pc) -> np.ndarray:
    """Summed chords of ``shapes`` ``(N, S, S)``: each pixel near a rim or an edge (see
    ``_RIM_TOL_MM``) the mean over ``_BODY_SUBPIXELS``^2 sub-rays, the others the central
    value. ``pr``, ``pc``: ``(N, S)`` the windows' pixel rows and columns from the detector
    centre."""
    src, det, u, v = geom.src[view], geom.det[view], geom.u[view], geom.v[view]
    centre = detector_chords(shapes, src, det, u, v, pr[:, :, None], pc[:, None, :])  # (N, S, S)
    k, i, j = np.nonzero(np.abs(_laplacian(centre)) > _RIM_TOL_MM)
    if k.size:
        n = _BODY_SUBPIXELS
        o = (np.arange(n) + 0.5) / n - 0.5
        p_r, p_c = pr[k, i], pc[k, j]  # (P,)
        sub = detector_chords(shapes, src, det, u, v, p_r + o[:, None, None], p_c + o[None, :, None])  # (n, n, P)
        centre[k, i, j] = sub.mean(axis=(0, 1))
    return centre


def _laplacian(img: np.ndarray) -> np.ndarray:
    """``img`` ``(N, S, S)`` minus the mean of its 4 neighbours, the border repeated beyond the edges."""
    n, h, w = img.shape
    pad = np.empty((n, h + 2, w + 2))  # (N, S + 2, S + 2); the corners are never read
    pad[:, 1:-1, 1:-1] = img
    pad[:, 0, 1:-1], pad[:, -1, 1:-1] = img[:, 0], img[:, -1]
    pad[:, 1:-1, 0], pad[:, 1:-1, -1] = img[:, :, 0], img[:, :, -1]
    return img - 0.25 * (pad[:, :-2, 1:-1] + pad[:, 2:, 1:-1] + pad[:, 1:-1, :-2] + pad[:, 1:-1, 2:])


def render_windows(
    geom: ConeBeamGeometry,
    centres_mm,
    radius_mm: float,
    win: Windows,
    body=(),
    blur_px=0.0,
    view: int = 0,
    others_mm=None,
):
    """Exact line integrals (chord lengths, mm) over the windows, optionally blurred.

    Args:
        geom: the view's geometry at the current pose estimate (raw pixels).
        centres_mm: ``(N, 3)`` the windows' spheres: sphere ``i`` is rendered in window ``i`` only,
            ``2 sqrt(R^2 - d^2)`` per ray at distance ``d`` from its centre, each pixel the mean
            over ``TEMPLATE_SUBPIXELS``^2 sub-rays across its area, at the pixel offsets
            :data:`TEMPLATE_OFFSETS` (for the exact sub-pixel derivatives the shift rests on).
        radius_mm: the spheres' radius.
        win: the windows.
        body: ``((material, shapes), ...)`` of :func:`ctgym.samples.chords.holder_body`: each
            material's summed chords through its shapes, over every window (pixel means at its
            rims, see :func:`render_body`), with its derivatives along rows and columns by central
            differences on the pixel grid.
        blur_px: standard deviation of a Gaussian point-spread function applied to all (the
            system's blur: focal spot, detector, or a simulation's voxels), raw pixels, or a
            sequence of them (rendered once, blurred for each); rendered on windows padded by
            ``3 blur_px`` so the borders are right.
        others_mm: ``(K, 3)`` every other calibration sphere (all of the holder's may be given:
            a window's own sphere, at distance 0, is left out): their summed chords in each
            window are added to the body, as one more "material", so a neighbour's shadow
            reaching into a window is explained.

    Returns:
        ``(spheres (5, N, S, S), body (M, 3, N, S, S))`` -- the body as value, d/d row, d/d col --
        or a list of such pairs when ``blur_px`` is a sequence.
    """
    blurs = [float(blur_px)] if np.ndim(blur_px) == 0 else [float(b) for b in blur_px]
    spheres = render_spheres(geom, centres_mm, radius_mm, win, blurs, view)
    body_img = render_body(geom, win, body, blurs, view, others_mm, centres_mm, radius_mm)
    out = list(zip(spheres, body_img, strict=True))
    return out[0] if np.ndim(blur_px) == 0 else out


def _padded(win: Windows, pad: int) -> Windows:
    """The windows extended by ``pad`` consecutive pixels on every side (rows and cols only)."""
    ext = np.arange(-pad, 0)
    rows = np.concatenate([win.rows[:, :1] + ext, win.rows, win.rows[:, -1:] - ext[::-1]], axis=1)
    cols = np.concatenate([win.cols[:, :1] + ext, win.cols, win.cols[:, -1:] - ext[::-1]], axis=1)
    return win._replace(rows=rows, cols=cols)


def _pad_for(blurs) -> int:
    return int(np.ceil(3.0 * max(blurs))) + 1  # + 1: the body's central differences


def render_spheres(geom: ConeBeamGeometry, centres_mm, radius_mm: float, win: Windows, blurs=(0.0,), view: int = 0):
    """Templates ``(5, N, S, S)`` of the windows' own spheres, one per blur of ``blurs`` (a list).

    Pixel means over ``TEMPLATE_SUBPIXELS``^2 sub-rays, at the offsets :data:`TEMPLATE_OFFSETS`
    (see :func:`render_windows`).
    """
    pad = _pad_for(blurs)
    big = _padded(win, pad)
    n, sz = TEMPLATE_SUBPIXELS, big.rows.shape[1]
    # Only the box around the shadows is rendered finely (the rest of a window is background,
    # exactly 0): the pixels whose sub-rays (or the spare sub-rays of the shifted templates,
    # up to _SPARE_PX from their centre) can meet a shadow, within the windows (the padded ones
    # only where a blur reaches in from the pad).
    lo, hi = (0, sz) if max(blurs) > 0 else (pad, sz - pad)
    box = [lo, hi, lo, hi]  # rows, cols
    ext = _shadow_extent(geom, centres_mm, radius_mm, view) if len(big.rows) else None
    if ext is not None:
        first = (big.rows[:, 0].tolist(), big.cols[:, 0].tolist())
        reach = _SPARE_PX + 1e-6  # and a hair for the extent's rounding
        for axis in (0, 1):
            start = min(-((f - e + reach) // 1) for e, f in zip(ext[2 * axis], first[axis], strict=True))  # ceil
            stop = max((e - f + reach) // 1 for e, f in zip(ext[2 * axis + 1], first[axis], strict=True)) + 1  # floor
            box[2 * axis] = min(max(lo, start), hi)
            box[2 * axis + 1] = max(min(hi, stop), box[2 * axis])
    r_lo, r_hi, c_lo, c_hi = (int(x) for x in box)
    # half-chords: the factor 2 goes with the means' 1 / n^2 (powers of 2: the same numbers)
    fine = _fine_sphere_chords(
        geom, centres_mm, radius_mm, big.rows[:, r_lo:r_hi], big.cols[:, c_lo:c_hi], n, view, 1.0
    )
    n_win = len(big.rows)  # fine: (N, F_r, F_c)
    if max(blurs) <= 0:
        spheres = np.zeros((5, n_win, sz - 2 * pad, sz - 2 * pad))  # (5, N, S, S): T at TEMPLATE_OFFSETS
        _template_means(fine, n, spheres[:, :, r_lo - pad : r_hi - pad, c_lo - pad : c_hi - pad], 2.0)
        return [spheres for _ in blurs]
    spheres = np.zeros((5, n_win, sz, sz))  # (5, N, S', S'): T at the offsets of TEMPLATE_OFFSETS
    _template_means(fine, n, spheres[:, :, r_lo:r_hi, c_lo:c_hi], 2.0)
    inner = (Ellipsis, slice(pad, -pad), slice(pad, -pad))
    out = []
    for b in blurs:
        sp = gaussian_filter(spheres, b, mode="nearest", truncate=3.0, axes=(-2, -1)) if b > 0 else spheres
        out.append(sp[inner])  # (5, N, S, S)
    return out


def render_body(
    geom: ConeBeamGeometry,
    win: Windows,
    body=(),
    blurs=(0.0,),
    view: int = 0,
    others_mm=None,
    centres_mm=None,
    radius_mm: float = 0.0,
):
    """The body's chord images ``(M, 3, N, S, S)`` (value, d/d row, d/d col), one per blur of
    ``blurs``; the other spheres (``others_mm`` but each window's own, ``centres_mm``) as one more
    material (see :func:`render_windows`). The body's pixels are means over sub-rays where its
    path is not linear across the pixel (rims, edges), else the central value; the other spheres
    are sampled at the pixel centres (a background the fit's free coefficients absorb)."""
    pad = _pad_for(blurs)
    big = _padded(win, pad)
    n_win, sz = big.rows.shape
    rows_n, cols_n = geom.det_shape
    pr = big.rows - (rows_n - 1) / 2.0  # (N, S') pixel rows from the detector centre
    pc = big.cols - (cols_n - 1) / 2.0
    n_others = 0 if others_mm is None else len(others_mm)
    body_img = np.zeros((len(body) + (n_others > 0), n_win, sz, sz))  # (M, N, S', S')
    for m, (_, shapes) in enumerate(body):
        body_img[m] = _pixel_mean_chords(shapes, geom, view, pr, pc)
    if n_others:
        others = np.asarray(others_mm, dtype=np.float64).reshape(-1, 3)
        own = np.abs(others[None, :, :] - np.asarray(centres_mm, dtype=np.float64).reshape(-1, 1, 3)).max(axis=2) < 1e-9
        # Only the neighbours whose shadow reaches a window's pixel centres (its exact extent;
        # all of them where the extent has no bound).
        ext = _shadow_extent(geom, others, radius_mm, view)
        near = ~own  # (N, K)
        if ext is not None:
            r_lo, r_hi, c_lo, c_hi = (np.asarray(e)[None, :] for e in ext)
            near &= (
                (r_hi >= big.rows[:, :1])
                & (r_lo <= big.rows[:, -1:])
                & (c_hi >= big.cols[:, :1])
                & (c_lo <= big.cols[:, -1:])
            )
        win_i, sph_k = np.nonzero(near)
        if len(win_i):
            chords = _sphere_grid_chords(geom, others[sph_k], radius_mm, pr[win_i], pc[win_i], view)  # (P, S', S')
            other = body_img[-1]  # (N, S', S') at the pixel centres
            for p, i in enumerate(win_i):
                other[i] += chords[p]
    inner = slice(pad, sz - pad)
    below, above = slice(pad - 1, sz - pad - 1), slice(pad + 1, sz - pad + 1)  # pad >= 1
    out = []
    for b in blurs:
        bd = body_img
        if b > 0 and len(bd):
            bd = gaussian_filter(bd, b, mode="nearest", truncate=3.0, axes=(-2, -1))
        img = np.empty((len(bd), 3, n_win, sz - 2 * pad, sz - 2 * pad))  # (M, 3, N, S, S)
        img[:, 0] = bd[..., inner, inner]
        np.subtract(bd[..., above, inner], bd[..., below, inner], out=img[:, 1])  # central differences
        np.subtract(bd[..., inner, above], bd[..., inner, below], out=img[:, 2])
        img[:, 1:] *= 0.5
        out.append(img)
    return out
