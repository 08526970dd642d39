"""Exact images of the calibration spheres and the holder body over the fit's windows.

:func:`render_windows` renders, for each window, the line integral (chord length, mm) of its own
sphere -- each pixel the mean over sub-rays across its area, as a detector integrates -- at the
five pixel offsets :data:`TEMPLATE_OFFSETS` the shadow fit's derivatives need
(:func:`render_spheres`), and the known holder body's chord images with their row and column
derivatives (:func:`render_body`). The template carries the cone-beam offset between a shadow's
centre and the projection of the sphere's centre, so nothing is left to correct.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from ctgym.calibration.windows import Windows
from ctgym.geometry import ConeBeamGeometry
from ctgym.samples.chords import detector_chords

__all__ = [
    "FD_STEP_PX",
    "TEMPLATE_OFFSETS",
    "TEMPLATE_SUBPIXELS",
    "render_body",
    "render_spheres",
    "render_windows",
    "shadow_extent",
]

TEMPLATE_SUBPIXELS = 4
"""A template pixel is the mean of the sphere's chords over ``TEMPLATE_SUBPIXELS`` x
``TEMPLATE_SUBPIXELS`` sub-rays at the centres of a regular grid over the pixel: a detector pixel
integrates over its area (the simulation's ``ctgym.ct.holder_paths.SPHERE_SUBPIXELS`` grid), and a
point-sampled template of the sphere's steep rim would misplace its shadow."""

FD_STEP_PX = 1.0 / TEMPLATE_SUBPIXELS
"""Step of the central differences of the template, pixels: one sub-ray, so the shifted
templates are block means of the same fine grid."""

TEMPLATE_OFFSETS = np.array([[0.0, 0.0], [FD_STEP_PX, 0.0], [-FD_STEP_PX, 0.0], [0.0, FD_STEP_PX], [0.0, -FD_STEP_PX]])
"""``(5, 2)`` pixel-coordinate offsets ``(row, col)`` at which :func:`fit_shadows` wants ``T``."""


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
sub-ray, 0.5 - 0.5 / n, plus one step :data:`FD_STEP_PX`), pixels."""


def shadow_extent(geom: ConeBeamGeometry, centres_mm, radius_mm: float, view: int = 0):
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
differs from the central value by about ``l / 8``, a smooth term the fit's free body
coefficients absorb; a rim departs by millimetres (``docs/calibration.md``)."""

_BODY_SUBPIXELS = 2
"""Sub-rays per pixel side of the body's rims, fewer than the spheres' (the body is background:
its rims need not be placed to a hundredth of a pixel)."""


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
    ext = shadow_extent(geom, centres_mm, radius_mm, view) if len(big.rows) else None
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
        ext = shadow_extent(geom, others, radius_mm, view)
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
