"""The sub-pixel shadow fit: where each sphere's shadow lies relative to its template.

:func:`fit_shadows` is a linear least-squares fit, batched over windows, of a quadratic
background, the known holder body's chord images and the exact image of the sphere at the
current pose estimate (``ctgym.calibration.templates``) with its derivatives, whose coefficients
give the shadow's shift from where the estimate puts it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ctgym.calibration.templates import FD_STEP_PX
from ctgym.calibration.windows import Windows

__all__ = ["ShadowFit", "fit_shadows", "window_noise"]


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
    counts (``exp(-value)``), and pixels the model cannot explain (residual beyond
    ``_REJECT_SIGMAS`` noise sigmas or ``_REJECT_FLOOR`` of the shadow's peak: the edge of an
    unknown sample or absorber) are left out, in up to ``passes`` weighted refits.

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
    t = templates[0]
    # Shifting the shadow by +d moves its image to coordinates -d: dT/d(shift) = -dT/d(coord).
    t_r = -(templates[1] - templates[2]) / (2 * FD_STEP_PX)
    t_c = -(templates[3] - templates[4]) / (2 * FD_STEP_PX)
    background, sphere, total = _model_columns(t, win, body, shadow)
    target = values.reshape(n, -1)
    mask0 = win.mask.reshape(n, -1)
    lin = _linear_fit(background, sphere, total, t, t_r, t_c, target, mask0, shadow)
    # The noise from the first residual: the fit took out the shadow and the body, leaving noise
    # and whatever it cannot explain, which the Laplacian's median ignores.
    noise = window_noise(lin.res.reshape(values.shape), win.mask)  # (N,)
    weight = _count_weights(target - lin.res, mask0)
    peak = np.abs(lin.shadow).reshape(n, -1).max(axis=1)
    grad = (np.abs(lin.slope) * np.hypot(t_r, t_c)).reshape(n, -1)
    tol = np.maximum(_REJECT_SIGMAS * noise, _REJECT_FLOOR * peak)[:, None] + 2.0 * slack_px * grad
    rss = (mask0 * lin.res**2).sum(axis=1)  # before anything is left out
    keep, coef, res, gram = _refit_explained(lin, target, mask0, weight, tol, passes)
    return _summary(lin, t, coef, res, gram, keep, weight, mask0, noise)._replace(rss=rss)


class _LinearFit(NamedTuple):
    """The first, unweighted fit of every window (see :func:`_linear_fit`)."""

    design: np.ndarray  # (N, P, Q) the columns of the final model
    coef: np.ndarray  # (N, Q)
    res: np.ndarray  # (N, P) residual
    gram: np.ndarray  # (N, Q, Q)
    slope: np.ndarray  # (N, S, S) d(value)/d(chord) of the fitted shadow
    shadow: np.ndarray  # (N, S, S) the fitted shadow
    unit: np.ndarray  # (N,) the scale of the shift columns' coefficients


def _model_columns(t, win: Windows, body, shadow):
    """``(background, sphere, total)``: the background's columns (a quadratic in the pixel
    offsets; per body material its image and derivatives, and the squared summed body), the
    shadow's columns and the summed body image ``(N, S, S)`` (zeros without a body)."""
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
    return background, sphere, total


def _linear_fit(background, sphere, total, t, t_r, t_c, target, mask0, shadow) -> _LinearFit:
    """The unweighted fit over each whole window, with shift columns whose coefficients are
    ``unit`` times the shift in pixels."""
    n = target.shape[0]
    n_bg, n_sp = len(background), len(sphere)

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
        return _LinearFit(design, coef, res, gram, slope, fitted_shadow, a[:, 0])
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
    return _LinearFit(design, coef, res, gram, slope, fitted_shadow, np.ones(n))


def _count_weights(fitted: np.ndarray, mask0: np.ndarray) -> np.ndarray:
    """``(N, P)`` pixel weights of ``-log`` Poisson counts, ``exp(-value)`` of the fitted values,
    normalised to a mean of 1 over each window's pixels."""
    weight = np.exp(-np.clip(fitted - fitted.max(axis=1, keepdims=True), -30.0, 0.0))
    weight /= np.maximum(
        (weight * mask0).sum(axis=1, keepdims=True) / np.maximum(mask0.sum(axis=1, keepdims=True), 1), 1e-300
    )
    return weight


def _refit_explained(lin: _LinearFit, target, mask0, weight, tol, passes: int):
    """Weighted refits that leave out the pixels whose residual exceeds ``tol`` ``(N, P)``,
    ``passes`` times at most; only windows whose kept pixels changed are refitted.
    Returns ``(keep (N, P), coef, res, gram)``."""
    design, coef, res, gram = lin.design, lin.coef, lin.res, lin.gram
    n = target.shape[0]
    keep = mask0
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
    return keep, coef, res, gram


def _summary(lin: _LinearFit, t, coef, res, gram, keep, weight, mask0, noise) -> ShadowFit:
    """The shifts, their standard errors and the fit's quality figures (:class:`ShadowFit`, its
    ``rss`` left for the caller)."""
    n = len(coef)
    shadow, unit = lin.shadow, lin.unit
    inside0 = (t.reshape(n, -1) > 0) & mask0
    with np.errstate(divide="ignore", invalid="ignore"):
        amp = (shadow * (t > 0)).sum(axis=(1, 2)) / t.sum(axis=(1, 2))  # mean contrast per mm of chord
    n_par = lin.design.shape[2]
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
    return ShadowFit(shift, amp, sigma, misfit, expected, kept, None)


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
