"""Shared fixtures of the calibration tests: an exact analytic X-ray image of the holder.

The oracle is written independently of ``ctgym.calibration`` (its own rays from the ``cone_vec``
vectors, its own sphere and z-cylinder chords), so a shared mistake cannot hide.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.geometry import rotation_from_direction, rotation_matrix
from ctgym.samples import standard_holder

MU_AL = 0.08  # 1/mm, aluminium spheres (about 50 keV)
MU_POM = 0.03  # 1/mm, the holder body
PHOTONS_RAW = 1250.0  # photons per raw pixel: the fast config's 2e4 per 4x4-binned pixel


SUBPIXELS = 4
"""A pixel's value is the mean over SUBPIXELS x SUBPIXELS sub-rays on a regular grid over its area
(a detector integrates over a pixel; the physics and the templates use the same rule)."""


def pixel_rays(geom, subpixels=1):
    """Source ``(3,)`` and unit directions through view 0's pixels: ``(rows, cols, 3)`` through the
    centres, or ``(rows, cols, n, n, 3)`` through an ``n x n`` grid of sub-pixel points each."""
    rows, cols = geom.det_shape
    r = np.arange(rows) - (rows - 1) / 2.0
    c = np.arange(cols) - (cols - 1) / 2.0
    if subpixels > 1:
        o = (np.arange(subpixels) + 0.5) / subpixels - 0.5
        r = r[:, None, None, None] + o[None, None, :, None]  # (rows, 1, n, 1)
        c = c[None, :, None, None] + o[None, None, None, :]  # (1, cols, 1, n)
        pix = geom.det[0] + r[..., None] * geom.v[0] + c[..., None] * geom.u[0]  # (rows, cols, n, n, 3)
    else:
        pix = geom.det[0] + r[:, None, None] * geom.v[0] + c[None, :, None] * geom.u[0]
    ray = pix - geom.src[0]
    return geom.src[0], ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def sphere_chord(src, ray, centre, radius):
    w = np.asarray(centre, dtype=np.float64) - src
    t = ray @ w
    return 2.0 * np.sqrt(np.clip(radius**2 - (w @ w - t * t), 0.0, None))


def z_cylinder_chord(src, ray, radius, z0, z1):
    """Chord through ``x^2 + y^2 <= radius^2, z0 <= z <= z1``."""
    dx, dy, dz = ray[..., 0], ray[..., 1], ray[..., 2]
    a = dx * dx + dy * dy
    b = 2 * (src[0] * dx + src[1] * dy)
    c = src[0] ** 2 + src[1] ** 2 - radius**2
    disc = b * b - 4 * a * c
    ok = (disc > 0) & (a > 1e-15)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(ok, a, 1.0)
    t0, t1 = (-b - sq) / (2 * a_safe), (-b + sq) / (2 * a_safe)
    with np.errstate(divide="ignore", invalid="ignore"):
        s0, s1 = (z0 - src[2]) / dz, (z1 - src[2]) / dz
    lo, hi = np.maximum(t0, np.minimum(s0, s1)), np.minimum(t1, np.maximum(s0, s1))
    return np.where(ok, np.clip(hi - lo, 0.0, None), 0.0)


def render(geom, holder, *, body=True, extra_spheres=(), slabs=(), hide=(), subpixels=SUBPIXELS):
    """The exact ``-log`` image of the holder in view 0 of ``geom``, each pixel the mean line
    integral of its ``SUBPIXELS``^2 sub-rays.

    Args:
        holder: anything with ``sphere_centres_mm`` and ``sphere_radius_mm``.
        body: add the standard holder's POM disc (r 30, z -34..-18) and stem (r 5, z -95..-34);
            the spheres displace POM.
        extra_spheres: ``((centre, radius, mu), ...)`` not in the holder model.
        slabs: ``((lo (3,), hi (3,), mu), ...)`` axis-aligned boxes, e.g. an absorber.
        hide: indices of holder spheres left out of the image.
        subpixels: sub-rays per pixel side (1: the pixel centres).
    """
    src, ray = pixel_rays(geom, subpixels)
    if subpixels <= 1:
        ray = ray[:, :, None, None, :]
    out = np.zeros(ray.shape[:-1])  # (rows, cols, n, n) sub-rays; their mean at the end
    if body:
        out += MU_POM * (z_cylinder_chord(src, ray, 30.0, -34.0, -18.0) + z_cylinder_chord(src, ray, 5.0, -95.0, -34.0))
    contrast = MU_AL - (MU_POM if body else 0.0)
    for i, c in enumerate(np.asarray(holder.sphere_centres_mm)):
        if i not in hide:
            out += contrast * sphere_chord(src, ray, c, holder.sphere_radius_mm)
    for c, r, mu in extra_spheres:
        out += mu * sphere_chord(src, ray, c, r)
    for lo, hi, mu in slabs:
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (np.asarray(lo) - src) / ray, (np.asarray(hi) - src) / ray
        tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
        tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
        out += mu * np.clip(tmax - tmin, 0.0, None)
    return out.mean(axis=(-2, -1))  # the mean line integral over each pixel


def noisy(image, rng, photons=PHOTONS_RAW):
    """Poisson counts of ``photons`` per pixel, floored at half a photon as the physics does."""
    counts = rng.poisson(photons * np.exp(-image)).astype(np.float64)
    return -np.log(np.maximum(counts, 0.5) / photons)


def pose_pair(rng, direction=None, err_deg=0.1, err_mm=0.2):
    """A commanded pose and the real one, perturbed as ``RobotCell.real_pose`` does."""
    d = rng.normal(size=3) if direction is None else np.asarray(direction, dtype=np.float64)
    r_cmd = rotation_from_direction(d / np.linalg.norm(d), rng.uniform(0, 2 * np.pi))
    t_cmd = np.zeros(3)
    axis = rng.normal(size=3)
    r_real = rotation_matrix(axis, np.radians(err_deg) * rng.normal()) @ r_cmd
    return r_cmd, t_cmd, r_real, t_cmd + rng.normal(size=3) * err_mm


@pytest.fixture(scope="session")
def cfg():
    """The fast config; analytic images have no model error, so none is assumed (the default
    0.05 px is what a voxelised simulation needs, and would let the prior pull exact images)."""
    return load_config("fast", {"calibration.model_error_px": 0.0})


@pytest.fixture(scope="session")
def scanner(cfg):
    return cfg.scanner.setup()


@pytest.fixture(scope="session")
def holder():
    return standard_holder()


@pytest.fixture(scope="session")
def bare_holder(holder):
    """The standard holder's spheres without its parts: no body for the fit to model."""
    return SimpleNamespace(sphere_centres_mm=holder.sphere_centres_mm, sphere_radius_mm=holder.sphere_radius_mm)


@pytest.fixture(scope="session")
def oracle():
    """The analytic image and pose helpers of this module."""
    return SimpleNamespace(
        render=render,
        noisy=noisy,
        pose_pair=pose_pair,
        pixel_rays=pixel_rays,
        sphere_chord=sphere_chord,
        mu_al=MU_AL,
        mu_pom=MU_POM,
    )
