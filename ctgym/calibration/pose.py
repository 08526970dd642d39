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
where a shadow is about ``_WORK_RADIUS_PX`` pixels in radius at most (the raw image, binned by
an integer factor where its shadows are larger). The returned geometry has the scanner's binning.
The design's figures: ``docs/calibration.md``.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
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
is shared. Deeper overlaps, where the two shadows can no longer be told apart, make both spheres
unusable (side views line up the spheres of a ring)."""

_ALIGNED_PX = 0.5
"""Templates within this (median, pixels) of the shadows have their shape misfit judged."""

_BODY_STALE_PX = 0.5
"""The body's image is re-rendered once the pose has moved the shadows this far (pixels) since it
was: its free coefficients absorb a smaller misplacement to first order."""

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
(less: a round template's even part does not bias the shift). A start pulled onto the blobs by
the prior usually needs one round; one from the commanded pose alone (no prior), a pixel or two
off, takes the second."""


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
    # Its matrices are small: BLAS threads only contend. One thread for the whole calibration.
    with _BLAS.limit(limits=1, user_api="blas"):
        return _calibrate(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics)


@dataclass
class _View:
    """One calibration's fixed inputs at the working resolution, and the reasons spheres were refused."""

    img: np.ndarray  # (rows, cols) working-resolution -log image
    scanner: ScannerSetup
    cam: object  # the working-resolution PinholeCamera
    b: int  # working binning of the raw image
    centres: np.ndarray  # (N, 3) sphere centres, sample frame, mm
    radius: float  # sphere radius, mm
    body: tuple  # holder_body
    hardening: object  # holder_response, or None
    cfg: CalibrationConfig
    r_cmd: np.ndarray  # (3, 3) commanded rotation
    t_cmd: np.ndarray  # (3,) commanded translation, mm
    a_typical: float  # median shadow radius, working px
    fit_radius: np.ndarray  # (N,) fit window radius, working px
    gate: float  # blob gating distance, working px
    floor: float  # outlier floor, working px
    prior: tuple  # (rotation std per axis rad, translation std mm), or (None, None)
    reasons: dict = field(default_factory=dict)  # sphere index -> why it is not used

    @property
    def unit(self) -> str:
        return "px" if self.b == 1 else f"px ({self.b}x{self.b}-binned)"

    def fail(self, problem: str):
        """Raise ``CalibrationError`` with ``problem`` and every refused sphere's reason."""
        why = "; ".join(f"sphere {i}: {self.reasons[i]}" for i in sorted(self.reasons))
        raise CalibrationError(f"{problem}" + (f" ({why})" if why else ""))

    def require(self, used: np.ndarray) -> None:
        """Refuse with fewer than ``min_spheres`` usable spheres."""
        if len(used) < self.cfg.min_spheres:
            self.fail(
                f"only {len(used)} of {len(self.centres)} spheres usable, need min_spheres={self.cfg.min_spheres}"
            )


@dataclass
class _Estimate:
    """The refinement's state: the pose, the spheres in use, their measured centres and windows."""

    rot: np.ndarray  # (3, 3)
    trans: np.ndarray  # (3,) mm
    rvec: np.ndarray  # OpenCV rotation vector of the image-only pose
    tvec: np.ndarray  # OpenCV translation of the image-only pose
    used: np.ndarray  # (K,) indices of the spheres in use
    geom: ConeBeamGeometry  # the view at the current pose, working pixels
    win: Windows  # the fit windows (made once, at the start pose)
    win_ids: np.ndarray  # the spheres of the windows
    body_img: np.ndarray  # (M, 3, K, S, S) the body's image over the windows
    blur: float | None  # the system's blur, raw px (None: not estimated yet)
    obs: np.ndarray | None = None  # (K, 2) measured shadow centres, working px
    sigma: np.ndarray | None = None  # (K,) their standard errors, working px
    extra: np.ndarray | None = None  # the sample's equivalent path in front of each window, mm
    step: float = 1.0  # how far the templates may sit off the shadows, px
    moved: float = 0.0  # how far the shadows moved since the body was rendered, px


def _working_view(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics) -> tuple[_View, np.ndarray]:
    """The image at the working resolution and the calibration's fixed inputs, and the shadows'
    major semi-axes ``(N,)`` in working pixels.

    Work where a shadow is about ``_WORK_RADIUS_PX`` across: the raw pixels of a small detector,
    the raw image binned ``b x b`` for a fine one. Pixel figures of the result are working pixels.
    """
    centres = np.asarray(sample.sphere_centres_mm, dtype=np.float64).reshape(-1, 3)
    radius = float(sample.sphere_radius_mm)
    body, hardening = _holder_model_of(sample, physics)
    r_cmd = np.asarray(rotation_cmd, dtype=np.float64).reshape(3, 3)
    t_cmd = np.asarray(translation_cmd_mm, dtype=np.float64).reshape(3)
    # The shadows' sizes in the lab frame, where the view is fixed: the same conics, no new geometry.
    raw_axes = shadow_ellipses(_lab_geometry(scanner), centres @ r_cmd.T + t_cmd, radius)[1]
    b = _working_binning(scanner, statistics.median(raw_axes[:, 0].tolist()))
    if b > 1:
        img = img.reshape(img.shape[0] // b, b, img.shape[1] // b, b).mean(axis=(1, 3))
    a_major = raw_axes[:, 0] / b  # binning scales the shadows' pixel sizes exactly
    a_typical = statistics.median(a_major.tolist())  # the typical shadow radius, px
    disc = a_major + max(1.5, 0.1 * a_typical)  # each shadow with room for the pose error, px
    # The arm's rotation error is an angle of std prior_deg about a random axis (RobotConfig), so
    # prior_deg / sqrt(3) per axis; its translation error is prior_mm per axis.
    prior = (np.radians(cfg.prior_deg) / np.sqrt(3.0), cfg.prior_mm) if cfg.prior_deg and cfg.prior_mm else (None, None)
    return _View(
        img=img,
        scanner=scanner,
        cam=camera_for(scanner, b),
        b=b,
        centres=centres,
        radius=radius,
        body=body,
        hardening=hardening,
        cfg=cfg,
        r_cmd=r_cmd,
        t_cmd=t_cmd,
        a_typical=a_typical,
        fit_radius=disc + max(3.0, 0.5 * a_typical),  # and a ring of background around it
        gate=cfg.gate_mm * scanner.magnification / (scanner.pixel_mm * b),
        floor=_OUTLIER_FLOOR * cfg.max_reprojection_px / b,
        prior=prior,
    ), a_major


def _usable_spheres(view: _View, pred: np.ndarray, a_major: np.ndarray) -> np.ndarray:
    """The spheres whose predicted shadows ``pred`` ``(N, 2)`` stay on the detector and overlap
    no other by more than ``_OVERLAP_DEPTH_PX`` (a neighbour's shadow reaching into a window is in
    the fit's model); the others' reasons go into ``view.reasons``."""
    rows, cols = view.img.shape
    reach = view.fit_radius + view.gate + 1.0
    for i in range(len(pred)):
        (r, c), h = pred[i], reach[i]
        if r - h < 0 or c - h < 0 or r + h > rows - 1 or c + h > cols - 1:
            view.reasons[i] = f"its shadow (predicted at row {r:.1f}, col {c:.1f}) leaves the detector"
    dist = np.linalg.norm(pred[:, None] - pred[None], axis=2)  # (N, N)
    clear = a_major[:, None] + a_major[None, :] - _OVERLAP_DEPTH_PX
    for i, j in zip(*np.nonzero(np.triu(dist < clear, k=1)), strict=True):
        msg = "its shadow overlaps sphere {} ({:.1f} px apart, need {:.1f})"
        view.reasons.setdefault(int(i), msg.format(j, dist[i, j], clear[i, j]))
        view.reasons.setdefault(int(j), msg.format(i, dist[i, j], clear[i, j]))
    cand = np.array([i for i in range(len(pred)) if i not in view.reasons], dtype=int)
    view.require(cand)
    return cand


def _matched_blobs(view: _View, pred: np.ndarray, cand: np.ndarray):
    """``(used, blob_rc (K, 2), blob_sigma (K,))``: the candidate spheres ``cand`` with a blob
    within the gate of their prediction, and those blobs' centres and standard errors, px."""
    # Only the spheres still in the running set the threshold: overlapping pairs peak higher.
    blobs = detect_blobs(view.img, view.a_typical, pred[cand], n_reference=view.cfg.min_spheres, search_px=view.gate)
    # Every blob may be a sphere's: one merged with the body's rim or the sample is judged by the
    # shadow fit, which knows the body (merges of two spheres were excluded before).
    match = match_blobs(pred[cand], blobs.centre_rc, view.gate)
    for i, m in zip(cand, match, strict=True):
        if m < 0:
            view.reasons[i] = (
                f"no sphere shadow within {view.gate:.1f} {view.unit} of its predicted centre (hidden or missing)"
            )
    used = np.array([i for i in cand if i not in view.reasons], dtype=int)
    view.require(used)
    matched = match[np.isin(cand, used)]
    blob_sigma = np.where(blobs.single[matched], _BLOB_SIGMA_PX, 3.0 * _BLOB_SIGMA_PX)  # merged: less trusted
    return used, blobs.centre_rc[matched], blob_sigma


def _start_pose(view: _View, used: np.ndarray, blob_rc: np.ndarray, blob_sigma: np.ndarray) -> _Estimate:
    """The commanded pose pulled towards the blobs (one Gauss-Newton step of the fusion; the
    commanded pose itself without a prior), with the fit windows and the body's image there."""
    rot, trans = view.r_cmd, view.t_cmd
    if view.prior[0] is not None:
        rot, trans, _ = fuse(
            view.cam,
            view.centres[used],
            blob_rc,
            blob_sigma,
            view.r_cmd,
            view.t_cmd,
            view.r_cmd,
            view.t_cmd,
            *view.prior,
            iterations=1,
        )
    rvec, tvec = view.cam.pose_to_opencv(rot, trans)
    # The windows are made once, at the first pose, and so is the body's image (the holder body and
    # the other spheres, in every window's background) until the pose has moved by
    # _BODY_STALE_PX: smaller moves its free coefficients and derivative columns absorb. Each
    # window's own sphere, whose position is measured, is re-rendered at every pose.
    geom = view.scanner.geometry(rot, trans, binning=view.b)
    win = make_windows(project(view.cam, view.centres[used], rot, trans), view.fit_radius[used])
    # The templates carry the system's blur, known (cfg.blur_px) or, if not, estimated in the
    # second round (the first is still up to a pixel off, and misalignment would pass for blur).
    blur = view.cfg.blur_px
    body_img = render_body(geom, win, view.body, [blur or 0.0], 0, view.centres, view.centres[used], view.radius)[0]
    return _Estimate(rot, trans, rvec, tvec, used, geom, win, used, body_img, blur)


def _fit_round(view: _View, est: _Estimate, it: int):
    """Round ``it``'s shadow fit at the current pose: ``(fit, proj (K, 2))``, the windows of
    refused spheres dropped, the blur estimated in round 1 if unknown, the body re-rendered once
    the shadows have moved ``_BODY_STALE_PX``."""
    c = view.centres
    if it > 0:
        est.geom = view.scanner.geometry(est.rot, est.trans, binning=view.b)
    if len(est.win_ids) != len(est.used):  # spheres were refused: their windows go
        sel = np.isin(est.win_ids, est.used)
        est.win, est.win_ids, est.body_img = (
            Windows(*(a[sel] for a in est.win)),
            est.win_ids[sel],
            est.body_img[:, :, sel],
        )
        est.extra = None if est.extra is None else est.extra[sel]
    proj = project(view.cam, c[est.used], est.rot, est.trans)
    if it == 1 and est.blur is None:
        est.blur = _estimate_blur(view.img, est.geom, c[est.used], view.radius, est.win, view.body, c)
        est.moved = np.inf
    if it > 0 and est.moved > _BODY_STALE_PX:  # re-rendered where the pose moved
        est.body_img = render_body(est.geom, est.win, view.body, [est.blur], 0, c, c[est.used], view.radius)[0]
        est.moved = 0.0
    spheres = render_spheres(est.geom, c[est.used], view.radius, est.win, [est.blur or 0.0])[0]
    values = extract(view.img, est.win)
    shadow = None
    if view.hardening is not None:
        if est.extra is None:
            background = est.win.mask & (spheres[0] == 0) & (est.body_img[-1, 0] == 0)
            est.extra = equivalent_path(view.hardening, est.body_img[:, 0], values, background)
        shadow = exact_shadow(view.hardening, est.body_img[:, 0], spheres[0], est.extra, np.any(spheres != 0, axis=0))
    fit = fit_shadows(values, spheres, est.win, est.body_img, slack_px=min(est.step, 1.0), shadow=shadow)
    return fit, proj


def _drop_outliers(view: _View, est: _Estimate, proj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the image-only pose (OpenCV) and drop the worst sphere while one misses its
    reprojection and one can be spared; returns ``(residuals (K,), proj (K, 2))``."""
    c, cam = view.centres, view.cam
    est.rvec, est.tvec = _solve(cam, c[est.used], est.obs, est.rvec, est.tvec)
    while True:
        res = _residuals(cam, c[est.used], est.obs, est.rvec, est.tvec)
        score = res / _outlier_limit(res, est.sigma, view.floor)
        worst = int(np.argmax(score))
        if score[worst] <= 1.0 or len(est.used) <= view.cfg.min_spheres:
            return res, proj
        view.reasons[int(est.used[worst])] = f"outlier: residual {res[worst]:.3f} px after the pose fit"
        keep = np.arange(len(est.used)) != worst
        est.used, proj, est.obs, est.sigma = est.used[keep], proj[keep], est.obs[keep], est.sigma[keep]
        est.rvec, est.tvec = _solve(cam, c[est.used], est.obs, est.rvec, est.tvec)


def _refine_round(view: _View, est: _Estimate, it: int) -> bool:
    """One round of re-centring: fit the shadows, refuse the untrustworthy, solve the image-only
    pose, fuse it with the commanded one. Returns whether the pose has converged."""
    fit, proj = _fit_round(view, est, it)
    # While the templates still sit far off the shadows (no prior pulled the start onto the
    # blobs) their misfit is misalignment; the last round always judges the shapes.
    off = np.linalg.norm(fit.shift_rc, axis=1)
    found = off[np.isfinite(off)].tolist()  # NaN: no shadow in the window
    aligned = bool(found) and statistics.median(found) < _ALIGNED_PX
    keep = ~_judge(fit, est.used, view.reasons, shape_test=aligned or it == view.cfg.refine_iterations - 1)
    est.used, proj, est.obs, est.sigma = est.used[keep], proj[keep], proj[keep] + fit.shift_rc[keep], fit.sigma_px[keep]
    view.require(est.used)
    # The image alone (OpenCV), for the consistency of the spheres among themselves.
    res, proj = _drop_outliers(view, est, proj)
    # Then with the arm's pose as a prior; the spheres' errors scaled up if their scatter says so.
    r_img, t_img = view.cam.pose_from_opencv(est.rvec, est.tvec)
    sig_eff = np.hypot(est.sigma * _birge(res, est.sigma, len(est.used)), view.cfg.model_error_px / view.b)
    # One Gauss-Newton step from the image-only pose: over the prior's pull the problem is linear
    # far below the noise.
    est.rot, est.trans, _ = fuse(
        view.cam,
        view.centres[est.used],
        est.obs,
        sig_eff,
        r_img,
        t_img,
        view.r_cmd,
        view.t_cmd,
        *view.prior,
        iterations=1,
    )
    # How far the new pose moves the shadows: the templates' misalignment in the next round.
    est.step = float(np.abs(project(view.cam, view.centres[est.used], est.rot, est.trans) - proj).max())
    est.moved += est.step
    left = est.step**2 / view.a_typical  # the misalignment the step leaves, px
    # (An unknown blur is estimated in the second round: it always comes.)
    return left < max(_CONVERGED_PX, _CONVERGED_SIGMAS * statistics.median(est.sigma.tolist())) and (
        est.blur is not None or it > 0
    )


def _accept(view: _View, est: _Estimate) -> CalibratedPose:
    """The calibrated pose, or ``CalibrationError`` for a sphere that misses its reprojection, an
    RMS reprojection error above ``max_reprojection_px`` or a correction beyond the limits."""
    cfg, cam, b, used, c = view.cfg, view.cam, view.b, est.used, view.centres
    res = _residuals(cam, c[used], est.obs, est.rvec, est.tvec)
    score = res / _outlier_limit(res, est.sigma, view.floor)
    if np.any(score > 1.0):
        worst = int(np.argmax(score))
        limit = res[worst] / score[worst]
        view.fail(
            f"sphere {used[worst]} misses its reprojection by {res[worst] * b:.3f} raw px (limit "
            f"{limit * b:.3f}) and with {len(used)} spheres left, min_spheres={cfg.min_spheres}, none can be spared "
            "to find the culprit"
        )
    rms_img = float(np.sqrt(np.mean(res**2))) * b
    if rms_img > cfg.max_reprojection_px:
        view.fail(
            f"RMS reprojection error {rms_img:.3f} raw px over {len(used)} spheres exceeds max_reprojection_px="
            f"{cfg.max_reprojection_px}"
        )
    r_img, t_img = cam.pose_from_opencv(est.rvec, est.tvec)
    d_deg, d_mm = rotation_angle_deg(view.r_cmd, r_img), float(np.linalg.norm(t_img - view.t_cmd))
    if d_deg > cfg.max_correction_deg or d_mm > cfg.max_correction_mm:
        view.fail(
            f"the spheres put the pose {d_deg:.3f} deg and {d_mm:.3f} mm from the commanded one, beyond "
            f"max_correction_deg={cfg.max_correction_deg} / max_correction_mm={cfg.max_correction_mm}"
        )
    rot, trans = est.rot, est.trans
    rms = float(np.sqrt(np.mean(np.sum((project(cam, c[used], rot, trans) - est.obs) ** 2, axis=1)))) * b
    return CalibratedPose(rot, trans, view.scanner.geometry(rot, trans), rms, len(used), tuple(int(i) for i in used))


def _calibrate(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics=None) -> CalibratedPose:
    view, a_major = _working_view(img, sample, scanner, rotation_cmd, translation_cmd_mm, cfg, physics)
    pred = project(view.cam, view.centres, view.r_cmd, view.t_cmd)  # (N, 2)
    cand = _usable_spheres(view, pred, a_major)
    used, blob_rc, blob_sigma = _matched_blobs(view, pred, cand)
    est = _start_pose(view, used, blob_rc, blob_sigma)
    for it in range(cfg.refine_iterations):
        if _refine_round(view, est, it):
            break
    if est.obs is None:  # no refinement asked for: the blob centres, as detected
        est.obs, est.sigma = blob_rc, np.full(len(est.used), np.inf)
        est.rvec, est.tvec = _solve(view.cam, view.centres[est.used], est.obs, est.rvec, est.tvec)
        est.rot, est.trans = view.cam.pose_from_opencv(est.rvec, est.tvec)
    return _accept(view, est)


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
