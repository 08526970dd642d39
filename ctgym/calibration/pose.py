"""Calibrating one image: the sample pose from the holder's spheres, and its geometry.

:func:`calibrate` takes the raw-resolution ``-log`` image of one view, the sample (the holder's
sphere centres and radius, and its body parts), the scanner and the commanded pose, and returns
the pose that the spheres' shadows say the sample really had:

1. predict every sphere's shadow from the commanded pose (exact cone-tangent ellipses); spheres
   whose shadows would leave the detector or overlap another's by more than
   ``_OVERLAP_DEPTH_PX`` are not usable;
2. detect blobs (OpenCV: determinant-of-Hessian response, threshold, components, moments) and
   assign them to the predictions (Hungarian, gated): an extra blob is never assigned, a missing
   one leaves its sphere out;
3. start from the commanded pose, pulled towards the blob centres (a Gaussian fusion, below);
   then ``refine_iterations`` times: fit each shadow in a window with the exact image of its
   sphere at the current pose, each pixel the mean over sub-rays across its area
   (:func:`ctgym.calibration.shadow_fit.fit_shadows`: the cone-beam offset of a shadow's centre from
   the projected sphere centre is in the template, not in the estimate; the holder's body, the
   neighbouring spheres, beam hardening -- exactly, through the detector's response to the
   holder's materials, when the scanner's spectrum is given (:mod:`ctgym.calibration.hardening`),
   else to second order -- and the system's blur -- ``cfg.blur_px``, or estimated
   once if None -- are in the model), refuse spheres whose shadows are faint, misshapen or crossed by
   something unknown (partly hidden), solve the pose from the image alone with ``cv2.solvePnP``
   (iterative, seeded) and ``cv2.solvePnPRefineLM``, drop residual outliers, and fuse that
   with the commanded pose as a prior (:mod:`ctgym.calibration.fusion`: the arm's encoders are a
   measurement too; the image wins where it is sharper -- rotation, translation across the beam
   -- the arm where the image is weak, along the beam);
4. refuse (``CalibrationError``, saying why) with fewer than ``min_spheres`` usable spheres, a
   sphere that misses its reprojection when none can be spared, an RMS reprojection error above
   ``max_reprojection_px``, or an image-only pose beyond ``max_correction_deg`` /
   ``max_correction_mm`` from the commanded one -- never return a wrong geometry silently.

Pixel figures of the config and the result are raw (unbinned) detector pixels; the work is done
where a shadow is about 20 pixels in radius at most (raw pixels of the fast scale, 7 px; the raw
image binned 3 x 3 at the paper's scale, 67 / 3 px). The returned geometry has the scanner's binning.
"""

from __future__ import annotations

import statistics
from functools import lru_cache
from typing import NamedTuple, Protocol

import cv2
import numpy as np
from threadpoolctl import ThreadpoolController

from ctgym.calibration.blobs import detect_blobs, match_blobs
from ctgym.calibration.camera import camera_for, shadow_ellipses
from ctgym.calibration.fusion import fuse, project
from ctgym.calibration.hardening import equivalent_path, exact_shadow, holder_response
from ctgym.calibration.shadow_fit import fit_shadows
from ctgym.calibration.templates import render_body, render_spheres, render_windows
from ctgym.calibration.windows import Windows, extract, make_windows
from ctgym.config import CalibrationConfig, PhysicsConfig
from ctgym.errors import CalibrationError, GeometryError
from ctgym.geometry import ConeBeamGeometry, ScannerSetup, rotation_angle_deg
from ctgym.samples.chords import holder_body

__all__ = ["CalibratedPose", "SphereHolder", "calibrate", "calibrated_or_commanded"]

_BLAS = ThreadpoolController()

_OUTLIER_SIGMAS = 5.0
"""A sphere whose residual exceeds this many standard errors of its centre is an outlier."""

_OUTLIER_SCATTER = 3.0
"""... nor this many times the median residual of the spheres."""

_OUTLIER_FLOOR = 0.25
"""... or this fraction of ``max_reprojection_px``, whichever is larger (model errors, not noise)."""

_AMPLITUDE_RANGE = (0.6, 1.5)
"""A shadow's contrast relative to the median sphere's; outside it, the sphere is partly hidden."""

_MAX_SHAPE_MISFIT = 0.25
"""Largest RMS misfit, beyond noise, of a shadow to the exact sphere image, relative to the
shadow's RMS: beam hardening makes ~0.05, a sphere a quarter hidden several times that."""

_MIN_KEPT = 0.75
"""Smallest fraction of a shadow's pixels the fit must explain (see ``fit_shadows``)."""

_BLUR_CANDIDATES_PX = (0.0, 1.0, 2.0)
"""Point-spread widths (std, raw pixels) tried by ``_estimate_blur`` (``cfg.blur_px`` None)."""

_OVERLAP_DEPTH_PX = 2.0
"""How deep (pixels, along the line of centres) two predicted shadows may overlap and both still be
used: the neighbour's exact shadow is in each window's model, so only the overlap's outer rim
(about a third of a 6 px shadow's radius) is shared. Deeper overlaps, where the two shadows can no
longer be told apart, make both spheres unusable. Side views line up the spheres of a ring; with
1 px of clearance asked instead, 5 % of the fast benchmark's poses failed, with this 2 %."""

_ALIGNED_PX = 0.5
"""Templates within this (median, pixels) of the shadows have their shape misfit judged."""

_BODY_STALE_PX = 0.5
"""The body's image is re-rendered once the pose has moved the shadows this far (pixels) since it
was: its free coefficients absorb a smaller misplacement to first order (a 0.4 px old body image
leaves 0.003 deg in a noise-free image; on 40 noise-free views from the image alone, 0.011 mm
along the beam with this against 0.009 mm with 0.05 px, for one 4 ms render fewer)."""

_BLOB_SIGMA_PX = 1.0
"""Standard error assumed for a blob's centre (detection, before any sub-pixel fit), pixels."""

_WORK_RADIUS_PX = 20.0
"""Shadow radius (pixels) of the working resolution: raw images with larger shadows are binned."""

_CONVERGED_PX = 1e-4
_CONVERGED_SIGMAS = 0.5
"""Stop re-centring once the templates' misalignment left by the last step is below the larger
of ``_CONVERGED_PX`` pixels and ``_CONVERGED_SIGMAS`` of the centres' standard error (what is
left is noise). Each fit is linear in the shift about its template, so a step of ``s`` pixels
leaves an error of second order at most, about ``s^2 / a`` for shadows of radius ``a`` pixels
(less: a round template's even part does not bias the shift). On the ``fast`` benchmark the
prior-pulled start needs one round in most views (the same pose errors as with two rounds
forced, 19 ms instead of 29 per image); a start from the commanded pose alone (no prior), a pixel
or two off, takes the second."""


class SphereHolder(Protocol):
    """What calibration needs of a sample: its holder's spheres (``ctgym.samples.Sample``)."""

    @property
    def sphere_centres_mm(self) -> np.ndarray: ...  # (N, 3) x, y, z in the sample frame

    @property
    def sphere_radius_mm(self) -> float: ...


class CalibratedPose(NamedTuple):
    """The pose of one view as the image says it was.

    Attributes:
        rotation: ``(3, 3)`` sample -> lab.
        translation_mm: ``(3,)`` sample origin in the lab, mm.
        geometry: the view's ``ConeBeamGeometry`` (one view) at the scanner's binning.
        reprojection_px: RMS distance of the corrected sphere centres to the reprojected ones, raw
            pixels (NaN when not calibrated).
        n_spheres: spheres the pose rests on (0 when not calibrated).
        spheres: indices of those spheres in the holder's ``sphere_centres_mm``.
        calibrated: False when this is the commanded pose (calibration disabled).
    """

    rotation: np.ndarray
    translation_mm: np.ndarray
    geometry: ConeBeamGeometry
    reprojection_px: float
    n_spheres: int
    spheres: tuple[int, ...] = ()
    calibrated: bool = True


def _as_image(image, scanner: ScannerSetup) -> np.ndarray:
    if hasattr(image, "detach"):  # a torch tensor, on any device
        image = image.detach().cpu().numpy()
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3 and img.shape[0] == 1:
        img = img[0]
    shape = (scanner.det_rows, scanner.det_cols)
    if img.shape != shape:
        raise GeometryError(
            f"calibration needs the raw-resolution image of shape {shape} (rows, cols), got {img.shape}"
        )
    finite = np.isfinite(img)
    if not finite.all():
        # Photon starvation: an infinite -log is "very attenuated"; it must not poison the fits.
        img = np.where(finite, img, np.max(img[finite]) if finite.any() else 0.0)
    return img


def _solve(cam, obj, img_rc, rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
    pts = np.ascontiguousarray(cam.to_image_points(img_rc))
    ok, rvec, tvec = cv2.solvePnP(
        np.ascontiguousarray(obj),
        pts,
        cam.matrix,
        None,
        rvec.reshape(3, 1).copy(),
        tvec.reshape(3, 1).copy(),
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        raise CalibrationError("cv2.solvePnP found no pose for the matched spheres")
    rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(obj), pts, cam.matrix, None, rvec, tvec)
    return rvec.reshape(3), tvec.reshape(3)


def _residuals(cam, obj, img_rc, rvec, tvec) -> np.ndarray:
    proj, _ = cv2.projectPoints(np.ascontiguousarray(obj), rvec, tvec, cam.matrix, None)
    return np.linalg.norm(cam.to_image_points(img_rc) - proj.reshape(-1, 2), axis=1)


def _estimate_blur(img, geom, centres, radius, win, body, others) -> float:
    """The Gaussian point-spread function (std, raw pixels) that best explains the shadows.

    Real scanners blur (focal spot, detector), and a simulation on voxels blurs by about half a
    voxel; a sharp template against a blurred shadow misreads the rims and the body's edges. The
    fit's first-pass residual summed over the spheres is evaluated on ``_BLUR_CANDIDATES_PX`` and
    a parabola through the best three gives the estimate.
    """
    values = extract(img, win)
    cand = np.asarray(_BLUR_CANDIDATES_PX)
    renders = render_windows(geom, centres, radius, win, body, blur_px=cand, others_mm=others)
    rss = np.array([np.nansum(fit_shadows(values, sp, win, bd, passes=0).rss) for sp, bd in renders])
    k = int(np.argmin(rss))
    if 0 < k < len(cand) - 1:
        y0, y1, y2 = rss[k - 1 : k + 2]
        curv = y0 - 2 * y1 + y2
        if curv > 0:
            return float(np.clip(cand[k] + 0.5 * (y0 - y2) / curv * (cand[1] - cand[0]), cand[0], cand[-1]))
    return float(cand[k])


def _outlier_limit(res: np.ndarray, sigma: np.ndarray, floor: float) -> np.ndarray:
    """Per sphere, the residual (px) beyond which it is an outlier: ``_OUTLIER_SIGMAS`` of its
    standard error, but never below ``floor`` nor ``_OUTLIER_SCATTER`` times the median residual
    (errors the standard errors do not know of -- a simulation's voxels -- are common to all)."""
    return np.maximum(np.maximum(_OUTLIER_SIGMAS * sigma, floor), _OUTLIER_SCATTER * statistics.median(res.tolist()))


def _working_binning(scanner: ScannerSetup, shadow_radius_raw_px: float) -> int:
    """The largest ``b`` dividing the detector with shadows still ``_WORK_RADIUS_PX`` across."""
    best = 1
    for b in range(2, int(shadow_radius_raw_px / _WORK_RADIUS_PX) + 1):
        if scanner.det_rows % b == 0 and scanner.det_cols % b == 0:
            best = b
    return best


def _birge(res: np.ndarray, sigma: np.ndarray, n: int) -> float:
    """How much larger the centres' errors are than their standard errors claim: the square root
    of chi^2 per degree of freedom of the image-only fit (``2n - 6``), at least 1."""
    dof = 2 * n - 6
    if dof <= 0 or not np.all(np.isfinite(sigma)):
        return 1.0
    return float(max(1.0, np.sqrt(np.sum((res / sigma) ** 2) / dof)))


def _judge(fit, used: np.ndarray, reasons: dict[int, str], shape_test: bool = True) -> np.ndarray:
    """Which fitted shadows cannot be trusted (``(K,)`` bool); their reasons go into ``reasons``.
    ``shape_test=False`` leaves the shape misfit unjudged (templates still far off the shadows
    misfit them by their misalignment, not by a hidden part)."""
    amp_ref = float(np.median(fit.amplitude))
    shape = np.sqrt(np.maximum(fit.misfit**2 - fit.noise**2, 0.0))
    missing = ~np.all(np.isfinite(fit.shift_rc), axis=1)
    dim = ~((_AMPLITUDE_RANGE[0] * amp_ref <= fit.amplitude) & (fit.amplitude <= _AMPLITUDE_RANGE[1] * amp_ref))
    cut = fit.kept < _MIN_KEPT
    odd = (shape > _MAX_SHAPE_MISFIT) if shape_test else np.zeros(len(used), bool)
    bad = missing | dim | cut | odd
    for k in np.flatnonzero(bad):  # the first test a sphere fails gives its reason
        if missing[k]:
            reasons[int(used[k])] = "no shadow in its window"
        elif dim[k]:
            reasons[int(used[k])] = (
                f"its shadow is {fit.amplitude[k] / amp_ref:.2f}x as dark as the others' (partly hidden)"
            )
        elif cut[k]:
            reasons[int(used[k])] = (
                f"only {fit.kept[k]:.0%} of its shadow fits a sphere on the holder body "
                "(partly hidden, or crossed by another structure)"
            )
        else:
            reasons[int(used[k])] = f"its shadow does not have a sphere's shape (misfit {shape[k]:.2f}; partly hidden)"
    return bad


@lru_cache(maxsize=8)
def _lab_geometry(scanner: ScannerSetup) -> ConeBeamGeometry:
    """The scanner's raw-pixel view in the lab frame (the sample frame of the identity pose)."""
    return scanner.geometry(np.eye(3), np.zeros(3), binning=1)


@lru_cache(maxsize=8)
def _holder_model(holder, physics: PhysicsConfig | None):
    """The holder's body (``holder_body``) and its response (``holder_response``; None without a
    spectrum); made once per holder and physics where the holder is hashable (a ``Holder`` is)."""
    body = holder_body(holder)
    return body, None if physics is None else holder_response(body, holder, physics)


def _holder_model_of(sample, physics: PhysicsConfig | None):
    holder = getattr(sample, "holder", sample)
    try:
        hash(holder)
    except TypeError:  # a holder-like object of the caller's: made afresh
        return _holder_model.__wrapped__(holder, physics)
    return _holder_model(holder, physics)


def calibrate(
    image,
    sample: SphereHolder,
    scanner: ScannerSetup,
    rotation_cmd,
    translation_cmd_mm,
    cfg: CalibrationConfig,
    physics: PhysicsConfig | None = None,
) -> CalibratedPose:
    """The calibrated pose and geometry of one view, from its spheres.

    Args:
        image: ``(rows, cols)`` raw-resolution ``-log`` image (NumPy array or torch tensor), as
            simulated with ``scanner.geometry(R, t, binning=1)``.
        sample: the sample, for ``sphere_centres_mm (N, 3)`` and ``sphere_radius_mm``.
        scanner: the scanner set-up; the returned geometry has its binning.
        rotation_cmd: ``(3, 3)`` commanded sample -> lab rotation (the prior).
        translation_cmd_mm: ``(3,)`` commanded sample origin in the lab, mm.
        cfg: calibration settings.
        physics: the scanner's measurement model (its spectrum): the shadows are then modelled
            with the detector's exact polychromatic response to the holder's materials
            (:mod:`ctgym.calibration.hardening`). ``None``, a spectrum not known: beam hardening
            to second order with free coefficients (about 0.05 mm of bias along the beam on the
            ``fast`` scale, noise-free).

    Raises:
        CalibrationError: fewer than ``cfg.min_spheres`` usable spheres (each unusable one with
            its reason: shadow off the detector, overlapping another, blob merged or cut, not
            found), RMS reprojection error above ``cfg.max_reprojection_px``, or a correction of
            the commanded pose beyond ``cfg.max_correction_deg`` / ``cfg.max_correction_mm``.
        GeometryError: the image does not have the raw detector shape.
    """
    img = _as_image(image, scanner)
    # Its matrices are small: BLAS threads only contend (on a shared machine a threaded gemm of
    # 8 x 18 x 5000 took seconds instead of milliseconds). One thread for the whole calibration.
    with _BLAS.limit(limits=1, user_api="blas"):
        return _calibrate(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics)


def _calibrate(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics=None) -> CalibratedPose:
    centres = np.asarray(sample.sphere_centres_mm, dtype=np.float64).reshape(-1, 3)
    radius = float(sample.sphere_radius_mm)
    body, hardening = _holder_model_of(sample, physics)
    r_cmd = np.asarray(rotation_cmd, dtype=np.float64).reshape(3, 3)
    t_cmd = np.asarray(translation_cmd_mm, dtype=np.float64).reshape(3)
    n = len(centres)
    need = cfg.min_spheres

    # Work where a shadow is about _WORK_RADIUS_PX across: the raw pixels of a small detector, the
    # raw image binned b x b for a fine one (a 67 px shadow holds little more position than a
    # 22 px one of 9 times the photons, and costs 9 times the pixels).
    # Pixel figures below are working pixels; raw ones are scaled.
    # The shadows' sizes in the lab frame, where the view is fixed: the same conics, no new geometry.
    raw_axes = shadow_ellipses(_lab_geometry(scanner), centres @ r_cmd.T + t_cmd, radius)[1]
    b = _working_binning(scanner, statistics.median(raw_axes[:, 0].tolist()))
    if b > 1:
        img = img.reshape(img.shape[0] // b, b, img.shape[1] // b, b).mean(axis=(1, 3))
    cam = camera_for(scanner, b)
    rows, cols = img.shape
    unit = "px" if b == 1 else f"px ({b}x{b}-binned)"

    pred = project(cam, centres, r_cmd, t_cmd)  # (N, 2)
    a_major = raw_axes[:, 0] / b  # binning scales the shadows' pixel sizes exactly
    a_typical = statistics.median(a_major.tolist())  # the typical shadow radius, px
    gate = cfg.gate_mm * scanner.magnification / (scanner.pixel_mm * b)
    disc = a_major + max(1.5, 0.1 * a_typical)  # each shadow with room for the pose error, px
    fit_radius = disc + max(3.0, 0.5 * a_typical)  # and a ring of background around it

    reasons: dict[int, str] = {}
    reach = fit_radius + gate + 1.0
    for i in range(n):
        (r, c), h = pred[i], reach[i]
        if r - h < 0 or c - h < 0 or r + h > rows - 1 or c + h > cols - 1:
            reasons[i] = f"its shadow (predicted at row {r:.1f}, col {c:.1f}) leaves the detector"
    # The shadows may overlap by _OVERLAP_DEPTH_PX at most: a neighbour's shadow reaching into a
    # window is in the fit's model (rendered at the current pose).
    dist = np.linalg.norm(pred[:, None] - pred[None], axis=2)  # (N, N)
    clear = a_major[:, None] + a_major[None, :] - _OVERLAP_DEPTH_PX
    for i, j in zip(*np.nonzero(np.triu(dist < clear, k=1)), strict=True):
        msg = "its shadow overlaps sphere {} ({:.1f} px apart, need {:.1f})"
        reasons.setdefault(int(i), msg.format(j, dist[i, j], clear[i, j]))
        reasons.setdefault(int(j), msg.format(i, dist[i, j], clear[i, j]))

    def fail(problem: str):
        why = "; ".join(f"sphere {i}: {reasons[i]}" for i in sorted(reasons))
        raise CalibrationError(f"{problem}" + (f" ({why})" if why else ""))

    # Only the spheres still in the running set the threshold: overlapping pairs peak higher.
    cand = np.array([i for i in range(n) if i not in reasons], dtype=int)
    if len(cand) < need:
        fail(f"only {len(cand)} of {n} spheres usable, need min_spheres={need}")
    blobs = detect_blobs(img, a_typical, pred[cand], n_reference=need, search_px=gate)
    # Every blob may be a sphere's: one merged with the body's rim or the sample is judged by the
    # shadow fit, which knows the body (merges of two spheres were excluded above).
    match = match_blobs(pred[cand], blobs.centre_rc, gate)
    for i, m in zip(cand, match, strict=True):
        if m < 0:
            reasons[i] = f"no sphere shadow within {gate:.1f} {unit} of its predicted centre (hidden or missing)"
    used = np.array([i for i in cand if i not in reasons], dtype=int)
    if len(used) < need:
        fail(f"only {len(used)} of {n} spheres usable, need min_spheres={need}")

    # The arm's rotation error is an angle of std prior_deg about a random axis (RobotConfig), so
    # prior_deg / sqrt(3) per axis; its translation error is prior_mm per axis.
    prior = (np.radians(cfg.prior_deg) / np.sqrt(3.0), cfg.prior_mm) if cfg.prior_deg and cfg.prior_mm else (None, None)
    # Start from the commanded pose pulled towards the blobs (good to a pixel or so each): with a
    # sound arm that changes little, with a poor one it brings the shadows into the fit's range.
    # (Without a prior a few blobs on edges could drag the start away: then the commanded pose.)
    matched = match[np.isin(cand, used)]
    blob_rc = blobs.centre_rc[matched]
    blob_sigma = np.where(blobs.single[matched], _BLOB_SIGMA_PX, 3.0 * _BLOB_SIGMA_PX)  # merged: less trusted
    rot, trans = r_cmd, t_cmd
    if prior[0] is not None:  # one Gauss-Newton step: a second moved the calibrated poses < 0.2 um
        rot, trans, _ = fuse(cam, centres[used], blob_rc, blob_sigma, r_cmd, t_cmd, r_cmd, t_cmd, *prior, iterations=1)
    rvec, tvec = cam.pose_to_opencv(rot, trans)
    floor = _OUTLIER_FLOOR * cfg.max_reprojection_px / b
    step = 1.0  # how far the templates may sit off the shadows
    obs = sigma = None
    # The windows are made once, at the first pose, and so is the body's image (the holder body and
    # the other spheres, in every window's background) until the pose has moved by
    # _BODY_STALE_PX: smaller moves its free coefficients and derivative columns absorb. Each
    # window's own sphere, whose position is measured, is re-rendered at every pose.
    geom = scanner.geometry(rot, trans, binning=b)
    win = make_windows(project(cam, centres[used], rot, trans), fit_radius[used])
    # The templates carry the system's blur, known (cfg.blur_px) or, if not, estimated in the
    # second round (the first is still up to a pixel off, and misalignment would pass for blur).
    blur = cfg.blur_px
    body_img = render_body(geom, win, body, [blur or 0.0], 0, centres, centres[used], radius)[0]
    extra = None  # the sample's equivalent path in front of each window, mm
    win_ids, moved = used, 0.0  # moved: how far the shadows moved since the body was rendered, px
    for it in range(cfg.refine_iterations):
        if it > 0:
            geom = scanner.geometry(rot, trans, binning=b)
        if len(win_ids) != len(used):  # spheres were refused: their windows go
            sel = np.isin(win_ids, used)
            win, win_ids, body_img = Windows(*(a[sel] for a in win)), win_ids[sel], body_img[:, :, sel]
            extra = None if extra is None else extra[sel]
        proj = project(cam, centres[used], rot, trans)
        if it == 1 and blur is None:
            blur = _estimate_blur(img, geom, centres[used], radius, win, body, centres)
            moved = np.inf
        if it > 0 and moved > _BODY_STALE_PX:  # re-rendered where the pose moved
            body_img = render_body(geom, win, body, [blur], 0, centres, centres[used], radius)[0]
            moved = 0.0
        spheres = render_spheres(geom, centres[used], radius, win, [blur or 0.0])[0]
        values = extract(img, win)
        shadow = None
        if hardening is not None:
            if extra is None:
                background = win.mask & (spheres[0] == 0) & (body_img[-1, 0] == 0)
                extra = equivalent_path(hardening, body_img[:, 0], values, background)
            shadow = exact_shadow(hardening, body_img[:, 0], spheres[0], extra, np.any(spheres != 0, axis=0))
        fit = fit_shadows(values, spheres, win, body_img, slack_px=min(step, 1.0), shadow=shadow)
        # While the templates still sit far off the shadows (no prior pulled the start onto the
        # blobs) their misfit is misalignment; the last round always judges the shapes.
        off = np.linalg.norm(fit.shift_rc, axis=1)
        found = off[np.isfinite(off)].tolist()  # NaN: no shadow in the window
        aligned = bool(found) and statistics.median(found) < _ALIGNED_PX
        keep = ~_judge(fit, used, reasons, shape_test=aligned or it == cfg.refine_iterations - 1)
        used, proj, obs, sigma = used[keep], proj[keep], proj[keep] + fit.shift_rc[keep], fit.sigma_px[keep]
        if len(used) < need:
            fail(f"only {len(used)} of {n} spheres usable, need min_spheres={need}")
        # The image alone (OpenCV), for the consistency of the spheres among themselves.
        rvec, tvec = _solve(cam, centres[used], obs, rvec, tvec)
        while True:
            res = _residuals(cam, centres[used], obs, rvec, tvec)
            score = res / _outlier_limit(res, sigma, floor)
            worst = int(np.argmax(score))
            if score[worst] <= 1.0 or len(used) <= need:
                break
            reasons[int(used[worst])] = f"outlier: residual {res[worst]:.3f} px after the pose fit"
            keep = np.arange(len(used)) != worst
            used, proj, obs, sigma = used[keep], proj[keep], obs[keep], sigma[keep]
            rvec, tvec = _solve(cam, centres[used], obs, rvec, tvec)
        # Then with the arm's pose as a prior; the spheres' errors scaled up if their scatter says so.
        r_img, t_img = cam.pose_from_opencv(rvec, tvec)
        sig_eff = np.hypot(sigma * _birge(res, sigma, len(used)), cfg.model_error_px / b)
        # One Gauss-Newton step from the image-only pose: over the prior's pull the problem is
        # linear far below the noise (a second step changes the pose by about 1e-4 deg).
        rot, trans, _ = fuse(cam, centres[used], obs, sig_eff, r_img, t_img, r_cmd, t_cmd, *prior, iterations=1)
        # How far the new pose moves the shadows: the templates' misalignment in the next round.
        step = float(np.abs(project(cam, centres[used], rot, trans) - proj).max())
        moved += step
        left = step**2 / a_typical  # the misalignment the step leaves, px
        # (An unknown blur is estimated in the second round: it always comes.)
        if left < max(_CONVERGED_PX, _CONVERGED_SIGMAS * statistics.median(sigma.tolist())) and (
            blur is not None or it > 0
        ):
            break
    if obs is None:  # no refinement asked for: the blob centres, as detected
        obs, sigma = blob_rc, np.full(len(used), np.inf)
        rvec, tvec = _solve(cam, centres[used], obs, rvec, tvec)
        rot, trans = cam.pose_from_opencv(rvec, tvec)

    res = _residuals(cam, centres[used], obs, rvec, tvec)
    score = res / _outlier_limit(res, sigma, floor)
    if np.any(score > 1.0):
        worst = int(np.argmax(score))
        limit = res[worst] / score[worst]
        fail(
            f"sphere {used[worst]} misses its reprojection by {res[worst] * b:.3f} raw px (limit "
            f"{limit * b:.3f}) and with {len(used)} spheres left, min_spheres={need}, none can be spared to find "
            "the culprit"
        )
    rms_img = float(np.sqrt(np.mean(res**2))) * b
    if rms_img > cfg.max_reprojection_px:
        fail(
            f"RMS reprojection error {rms_img:.3f} raw px over {len(used)} spheres exceeds max_reprojection_px="
            f"{cfg.max_reprojection_px}"
        )
    r_img, t_img = cam.pose_from_opencv(rvec, tvec)
    d_deg, d_mm = rotation_angle_deg(r_cmd, r_img), float(np.linalg.norm(t_img - t_cmd))
    if d_deg > cfg.max_correction_deg or d_mm > cfg.max_correction_mm:
        fail(
            f"the spheres put the pose {d_deg:.3f} deg and {d_mm:.3f} mm from the commanded one, beyond "
            f"max_correction_deg={cfg.max_correction_deg} / max_correction_mm={cfg.max_correction_mm}"
        )
    rms = float(np.sqrt(np.mean(np.sum((project(cam, centres[used], rot, trans) - obs) ** 2, axis=1)))) * b
    return CalibratedPose(rot, trans, scanner.geometry(rot, trans), rms, len(used), tuple(int(i) for i in used))


def calibrated_or_commanded(
    image,
    sample: SphereHolder,
    scanner: ScannerSetup,
    rotation_cmd,
    translation_cmd_mm,
    cfg: CalibrationConfig,
    physics: PhysicsConfig | None = None,
) -> CalibratedPose:
    """:func:`calibrate` when ``cfg.enabled``, else the commanded pose and its geometry.

    With calibration disabled the result has ``calibrated=False``, ``n_spheres=0`` and a NaN
    ``reprojection_px``, and nothing is raised: the caller reconstructs with the commanded
    geometry, as an uncalibrated scanner would.
    """
    if cfg.enabled:
        return calibrate(image, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics)
    rot = np.array(rotation_cmd, dtype=np.float64).reshape(3, 3)
    trans = np.array(translation_cmd_mm, dtype=np.float64).reshape(3)
    return CalibratedPose(rot, trans, scanner.geometry(rot, trans), float("nan"), 0, (), calibrated=False)
