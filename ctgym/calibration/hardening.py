"""The spheres' shadows as the polychromatic detector records them (beam hardening, exactly).

A sphere's shadow is not its chord image times a constant: the beam through the holder's body is
already hardened, and the sphere hardens it further, so its contrast per mm falls towards its
centre and behind thick body. A model that gets this wrong to second order misreads the shadows'
sizes, which a pose fit takes for magnification: about 0.05 mm along the beam on the ``fast``
scale, noise-free. With the scanner's spectrum known (``PhysicsConfig``: tube voltage, filters),
the detector's response ``p(L)`` to path lengths through the holder's materials is known
(:class:`ctgym.ct.detector.LineResponse`), and the shadow of sphere ``i`` in its window is exactly

    ``G = p(body - T - O, O + T) - p(body - O, O)``

with ``T`` the sphere's chords, ``O`` the other spheres' and the spheres displacing the body
material they sit in (the host). An unknown sample in front of a window hardens the beam too:
it is taken as ``h`` mm more host material, ``h`` read from the window's background
(:func:`equivalent_path`). Pixel arrays are ``(N, S, S)`` windows, paths in mm.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ctgym.config import PhysicsConfig
from ctgym.ct.detector import LineResponse

__all__ = ["HolderResponse", "equivalent_path", "exact_shadow", "holder_response"]

_BACKGROUND_PIXELS = 32
"""Background pixels per window the equivalent path is read from (evenly picked): the median of
32 noisy estimates is good to about a millimetre of POM, which changes a sphere's contrast by a
fraction of a percent and moves no shadow."""

_NEWTON_STEPS = 2
"""Newton steps of ``p(body + h) = value`` from ``h = 0`` (``p`` is smooth and concave in ``h``)."""


class HolderResponse(NamedTuple):
    """The detector's response to a window's materials and where the spheres sit.

    Attributes:
        response: ``LineResponse`` over the body's materials then the spheres' material.
        host: index of the body material the spheres displace, -1 for none (air).
        equivalent: index of the material an unknown sample's path is counted in (the host, or
            the body's first material).
    """

    response: LineResponse
    host: int
    equivalent: int


def holder_response(body, sample, physics: PhysicsConfig) -> HolderResponse | None:
    """The :class:`HolderResponse` of ``sample``'s holder, or None where the exact model does not
    apply: no body material (nothing to harden the beam but the spheres, and no equivalent
    material), or spheres embedded in different materials.

    Args:
        body: ``((material, shapes), ...)`` of :func:`ctgym.samples.chords.holder_body`.
        sample: ``sphere_centres_mm (N, 3)`` and ``sphere_material``.
        physics: the measurement model (spectrum).
    """
    if not len(body):
        return None
    centres = np.asarray(sample.sphere_centres_mm, dtype=np.float64).reshape(-1, 3)
    inside = np.stack([np.any([s.contains(centres) for s in shapes], axis=0) for _, shapes in body])  # (M, N)
    # Each sphere's host: the last material containing its centre (later parts overwrite), or -1.
    hosts = set(np.where(inside.any(axis=0), len(body) - 1 - np.argmax(inside[::-1], axis=0), -1).tolist())
    if len(hosts) != 1:
        return None
    host = hosts.pop()
    response = _line_response((*(m for m, _ in body), sample.sphere_material), physics)
    return HolderResponse(response, host, max(host, 0))


@lru_cache(maxsize=8)
def _line_response(materials: tuple[str, ...], physics: PhysicsConfig) -> LineResponse:
    # Single precision: a shadow is good to ~5e-7 (two values' difference), far below the pixels' noise.
    return LineResponse(materials, physics, single=True)


def _without_spheres(model: HolderResponse, paths: np.ndarray) -> np.ndarray:
    """``paths`` ``(M, ...)`` with the other spheres (the last material) taken out of their host."""
    base = paths.copy()
    if model.host >= 0:
        base[model.host] -= paths[-1]
    return base


def exact_shadow(model: HolderResponse, paths, own, extra=None, support=None):
    """The shadow a window's own sphere adds to the image, and its slope per mm of chord.

    Args:
        model: the holder's response.
        paths: ``(M, N, S, S)`` the body's materials then the other spheres' (the last).
        own: ``(N, S, S)`` the window's own sphere's chords.
        extra: ``(N,)`` the unknown sample's equivalent path per window (mm), or None.
        support: ``(N, S, S)`` bool, the pixels to evaluate (where ``own`` or its shifted
            templates are not zero); default where ``own > 0``. Both outputs are 0 elsewhere.

    Returns:
        ``(G, dG/dT)``, each ``(N, S, S)``.
    """
    base = _without_spheres(model, paths)
    if extra is not None:
        base[model.equivalent] += np.asarray(extra, dtype=np.float64)[:, None, None]
    sel = own > 0 if support is None else support
    b = base[:, sel]  # (M, P)
    f = b.copy()
    f[-1] += own[sel]
    if model.host >= 0:
        f[model.host] -= own[sel]
    value, grad = model.response(np.concatenate([f, b], axis=1))  # one pass over both
    p = sel.sum()
    shadow, slope = np.zeros(own.shape), np.zeros(own.shape)
    shadow[sel] = value[:p] - value[p:]
    slope[sel] = grad[-1, :p] - (grad[model.host, :p] if model.host >= 0 else 0.0)
    return shadow, slope


def equivalent_path(model: HolderResponse, paths, values, background) -> np.ndarray:
    """``(N,)`` mm of the equivalent material that, added to the known body, explains each
    window's background: the median over ``_BACKGROUND_PIXELS`` of its ``background`` pixels
    (evenly picked) of the path solving ``p(body + h) = value``; 0 for a window without any.

    Args:
        model: the holder's response.
        paths: ``(M, N, S, S)`` as for :func:`exact_shadow`.
        values: ``(N, S, S)`` the measured ``-log`` values.
        background: ``(N, S, S)`` bool, pixels outside every sphere's shadow.
    """
    base = _without_spheres(model, paths)
    n = len(values)
    k = _BACKGROUND_PIXELS
    flat_bg = background.reshape(n, -1)
    count = flat_bg.sum(axis=1)  # (N,)
    # The j-th of k picks of window i is its background pixel of rank j * count / k.
    order = np.argsort(~flat_bg, axis=1, kind="stable")  # background pixels first, in raster order
    rank = (np.arange(k)[None, :] * count[:, None]) // k  # (N, k)
    pix = np.take_along_axis(order, rank, axis=1)  # (N, k)
    win = np.repeat(np.arange(n), k)
    b = base.reshape(len(base), n, -1)[:, win, pix.ravel()]  # (M, N k)
    v = values.reshape(n, -1)[win, pix.ravel()]
    h = np.zeros(len(v))
    e = model.equivalent
    for _ in range(_NEWTON_STEPS):
        trial = b.copy()
        trial[e] += h
        p, g = model.response(trial)
        h = h + (v - p) / np.maximum(g[e], 1e-6)
    ranked = np.sort(h.reshape(n, k), axis=1)
    return np.where(count > 0, 0.5 * (ranked[:, (k - 1) // 2] + ranked[:, k // 2]), 0.0)  # the median
