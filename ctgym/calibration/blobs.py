"""Finding the calibration spheres' shadows in a ``-log`` image (pixel accuracy).

* :func:`detect_blobs` -- OpenCV: a determinant-of-Hessian blob response at the spheres' scale
  (the spheres are the strongest *compact* absorbers; steps, ramps and ridges of the holder body,
  plates and smooth backgrounds give almost none), a threshold relative to the spheres' own
  response, connected components, and response-weighted moments (centre, area, axis ratio).
* :func:`match_blobs` -- Hungarian assignment of blobs to the predicted sphere centres with a
  gating distance, so that a missing or an extra blob changes nothing else.

Pixel coordinates are detector ``(row, col)``, pixel centres at integers.
"""

from __future__ import annotations

import statistics
from typing import NamedTuple

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["Blobs", "blob_response", "detect_blobs", "match_blobs"]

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
