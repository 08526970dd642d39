"""The shadow fit's templates and body images against a direct reference: every sub-ray built as
a ``(..., 3)`` unit ray through ``ray_chords``, with the rules the renderer promises (pixel means
over ``TEMPLATE_SUBPIXELS``^2 sub-rays at each template offset; the body's pixel means over
``_BODY_SUBPIXELS``^2 sub-rays only where its Laplacian says it has a rim; the other spheres at the
pixel centres; a Gaussian blur over the padded windows)."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from ctgym.calibration import project_points, shadow_ellipses
from ctgym.calibration.templates import (
    _BODY_SUBPIXELS,
    _RIM_TOL_MM,
    TEMPLATE_OFFSETS,
    TEMPLATE_SUBPIXELS,
    render_body,
    render_spheres,
)
from ctgym.calibration.windows import make_windows
from ctgym.geometry import rotation_from_direction
from ctgym.samples import Sphere
from ctgym.samples.chords import holder_body, ray_chords

POSES = [((0.3, 0.2, 1.0), 0.4), ((1.0, 0.1, 0.05), 1.2), ((-0.2, 0.9, -0.4), 2.5)]
"""Beam directions (sample frame) and rolls: steep onto the disc (the spheres' shadows apart),
across it (its rim and the stem in the windows, neighbours' shadows in most), from below."""

TOL_MM = 1e-6
"""Rounding differs between the two ways to a chord (about 1e-11 mm^2 in ``R^2 - d^2`` at a
source distance of 300 mm), and ``2 sqrt(R^2 - d^2)`` turns that into up to a few 1e-6 mm for a
sub-ray that grazes a rim; anything wrong (an offset, a box too small, a missed rim) is
1e-3 mm or more."""


def unit_rays(geom, rows, cols):
    """Source ``(3,)`` and unit rays ``(..., 3)`` through the detector points at pixel coordinates
    ``rows``, ``cols`` (arrays of one shape, pixel indices)."""
    n_r, n_c = geom.det_shape
    point = (
        geom.det[0] + (cols - (n_c - 1) / 2.0)[..., None] * geom.u[0] + (rows - (n_r - 1) / 2.0)[..., None] * geom.v[0]
    )
    ray = point - geom.src[0]
    return geom.src[0], ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def sub_rays(geom, rows, cols, n, shift=(0.0, 0.0)):
    """Unit rays ``(S, S, n, n, 3)`` through an ``n x n`` grid over each pixel of ``rows x cols``."""
    o = (np.arange(n) + 0.5) / n - 0.5
    rr = rows[:, None, None, None] + shift[0] + o[None, None, :, None]
    cc = cols[None, :, None, None] + shift[1] + o[None, None, None, :]
    return unit_rays(geom, *np.broadcast_arrays(rr, cc))


def padded(win, pad):
    """Each window's rows and cols ``(N, S + 2 pad)``, ``pad`` more on each side."""
    ext = np.arange(-pad, win.rows.shape[1] + pad)
    return win.rows[:, :1] + ext, win.cols[:, :1] + ext


def setup(scanner, holder, pose, moved_mm=(0.0, 0.0, 0.0)):
    """Windows around the projected spheres at ``pose``, and the geometry to render at: the pose
    moved by ``moved_mm`` (the calibration re-renders templates in windows made at its first pose)."""
    rot = rotation_from_direction(np.asarray(pose[0]) / np.linalg.norm(pose[0]), pose[1])
    geom0 = scanner.geometry(rot, np.zeros(3), binning=1)
    proj = project_points(geom0, holder.sphere_centres_mm)[0]
    _, axes, _ = shadow_ellipses(geom0, holder.sphere_centres_mm, holder.sphere_radius_mm)
    win = make_windows(proj, axes[:, 0] + 5.0, proj, axes[:, 0] + 1.5)
    return scanner.geometry(rot, np.asarray(moved_mm), binning=1), win


def reference_spheres(geom, holder, win, pad=0):
    """``(5, N, S + 2 pad, S + 2 pad)``: window ``i``'s own sphere, pixel means at each offset."""
    rows, cols = padded(win, pad)
    n = TEMPLATE_SUBPIXELS
    out = np.zeros((len(TEMPLATE_OFFSETS), len(rows), rows.shape[1], cols.shape[1]))
    for i, centre in enumerate(holder.sphere_centres_mm):
        sphere = Sphere(tuple(centre), holder.sphere_radius_mm)
        for t, shift in enumerate(TEMPLATE_OFFSETS):
            src, ray = sub_rays(geom, rows[i], cols[i], n, shift)
            out[t, i] = ray_chords(sphere, src, ray).mean(axis=(-2, -1))
    return out


def reference_body(geom, holder, win, pad, others):
    """``(M, N, S + 2 pad, S + 2 pad)``: the body's rim rule, then the other spheres at the
    pixel centres, summed over all of them (the renderer picks the ones that can reach)."""
    rows, cols = padded(win, pad)
    mats = []
    for _, shapes in holder_body(holder):
        img = np.zeros((len(rows), rows.shape[1], cols.shape[1]))
        for i in range(len(rows)):
            src, ray = unit_rays(geom, *np.broadcast_arrays(rows[i][:, None] * 1.0, cols[i][None, :] * 1.0))
            centre = sum(ray_chords(s, src, ray) for s in shapes)
            p = np.pad(centre, 1, mode="edge")
            lap = centre - 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])
            src, sub = sub_rays(geom, rows[i], cols[i], _BODY_SUBPIXELS)
            mean = sum(ray_chords(s, src, sub) for s in shapes).mean(axis=(-2, -1))
            img[i] = np.where(np.abs(lap) > _RIM_TOL_MM, mean, centre)
        mats.append(img)
    if others:
        img = np.zeros_like(mats[0])
        for i, own in enumerate(holder.sphere_centres_mm):
            src, ray = unit_rays(geom, *np.broadcast_arrays(rows[i][:, None] * 1.0, cols[i][None, :] * 1.0))
            for c in holder.sphere_centres_mm:
                if np.linalg.norm(c - own) > 1e-9:
                    img[i] += ray_chords(Sphere(tuple(c), holder.sphere_radius_mm), src, ray)
        mats.append(img)
    return np.stack(mats)


def with_derivatives(img, pad):
    """``(M, 3, N, S, S)``: value, d/d row, d/d col (central differences) inside the pad."""
    inner = (Ellipsis, slice(pad, -pad), slice(pad, -pad))
    d_row = 0.5 * (np.roll(img, -1, axis=-2) - np.roll(img, 1, axis=-2))
    d_col = 0.5 * (np.roll(img, -1, axis=-1) - np.roll(img, 1, axis=-1))
    return np.stack([img, d_row, d_col], axis=1)[inner]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("moved_mm", [(0.0, 0.0, 0.0), (0.0, 1.2, -0.9)])
def test_sphere_templates_are_sub_ray_means(scanner, holder, pose, moved_mm):
    """Sharp templates equal the sub-ray means at every pixel of the windows (the renderer only
    works on the box its shadows can reach: nothing outside it may differ), also when the pose
    has moved the shadows 3-4 px off the windows' centres."""
    geom, win = setup(scanner, holder, pose, moved_mm)
    fast = render_spheres(geom, holder.sphere_centres_mm, holder.sphere_radius_mm, win, [0.0])[0]
    ref = reference_spheres(geom, holder, win)
    assert fast.shape == ref.shape
    np.testing.assert_allclose(fast, ref, rtol=0, atol=TOL_MM)
    assert (ref[0] > 0).sum(axis=(1, 2)).min() > 50  # every window holds a shadow


def test_blurred_sphere_templates(scanner, holder):
    """A blur is applied over the padded windows, the shadows reaching in from the pad included."""
    geom, win = setup(scanner, holder, POSES[1], (0.0, 1.2, -0.9))
    blur, pad = 1.0, 4  # render_spheres pads by ceil(3 blur) + 1
    sharp, blurred = render_spheres(geom, holder.sphere_centres_mm, holder.sphere_radius_mm, win, [0.0, blur])
    ref = reference_spheres(geom, holder, win, pad)
    np.testing.assert_allclose(sharp, ref[..., pad:-pad, pad:-pad], rtol=0, atol=TOL_MM)
    ref_blur = gaussian_filter(ref, blur, mode="nearest", truncate=3.0, axes=(-2, -1))[..., pad:-pad, pad:-pad]
    np.testing.assert_allclose(blurred, ref_blur, rtol=0, atol=TOL_MM)


@pytest.mark.parametrize("pose, overlap", list(zip(POSES, (False, True, True), strict=True)))
def test_body_images_follow_the_rim_rule(scanner, holder, pose, overlap):
    """The body (its pixel means where its Laplacian flags a rim, else the central ray) and the
    other spheres (at the pixel centres, only those whose shadows reach a window) with their
    central differences, against the same rule on ray_chords."""
    geom, win = setup(scanner, holder, pose)
    body = holder_body(holder)
    centres = holder.sphere_centres_mm
    fast = render_body(geom, win, body, [0.0], 0, centres, centres, holder.sphere_radius_mm)[0]
    ref = reference_body(geom, holder, win, 1, others=True)
    assert fast.shape == (2, 3, *win.mask.shape)
    np.testing.assert_allclose(fast, with_derivatives(ref, 1), rtol=0, atol=TOL_MM)
    assert np.any(ref[0] > 0) and np.any(ref[1] > 0) == overlap  # the body; neighbours' shadows
    bare = render_body(geom, win, body, [0.0])[0]
    np.testing.assert_allclose(bare, fast[:1], rtol=0, atol=0)


def test_blurred_body_images(scanner, holder):
    geom, win = setup(scanner, holder, POSES[1])
    blur, pad = 1.0, 4
    body = holder_body(holder)
    fast = render_body(geom, win, body, [blur], 0, None)[0]
    ref = gaussian_filter(
        reference_body(geom, holder, win, pad, others=False), blur, mode="nearest", truncate=3.0, axes=(-2, -1)
    )
    np.testing.assert_allclose(fast, with_derivatives(ref, pad), rtol=0, atol=TOL_MM)


@pytest.mark.parametrize("pose", POSES)
def test_shadow_extent_is_the_bounding_box_of_the_exact_shadow_ellipse(scanner, holder, pose):
    """``_shadow_extent`` (scalar, for the renders' boxes) and ``shadow_ellipses`` (the conic) are
    two derivations of the same tangent cone: the extent is the ellipse's centre plus and minus the
    square roots of the diagonal of its inverse shape matrix."""
    from ctgym.calibration.templates import shadow_extent

    geom, _ = setup(scanner, holder, pose, moved_mm=(0.4, -0.3, 0.2))
    centre, _, q = shadow_ellipses(geom, holder.sphere_centres_mm, holder.sphere_radius_mm)
    k = q[:, 2, 2] + np.einsum("ni,ni->n", q[:, :2, 2], centre)
    half = np.sqrt(np.diagonal(np.linalg.inv(-q[:, :2, :2] / k[:, None, None]), axis1=1, axis2=2))  # (N, 2)
    r_lo, r_hi, c_lo, c_hi = (
        np.asarray(e) for e in shadow_extent(geom, holder.sphere_centres_mm, holder.sphere_radius_mm)
    )
    np.testing.assert_allclose(r_lo, centre[:, 0] - half[:, 0], atol=1e-7)
    np.testing.assert_allclose(r_hi, centre[:, 0] + half[:, 0], atol=1e-7)
    np.testing.assert_allclose(c_lo, centre[:, 1] - half[:, 1], atol=1e-7)
    np.testing.assert_allclose(c_hi, centre[:, 1] + half[:, 1], atol=1e-7)
