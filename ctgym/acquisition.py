"""The acquisition loop (``docs/architecture.md``), owned by one object.

An ``AcquisitionSession`` holds the sample, the robot cell, the image pool, the current coarse
reconstruction and the score maps. ``scout()`` runs the scout scan over the coarse sphere and
initialises the dense map (paper, steps I and II); ``step(pixel)`` acquires one dense pixel and
updates reconstruction, segmentation, scores and the disc around it (step III);
``final_reconstruction()`` reconstructs the whole pool at full quality. ``updates`` keeps every
update of the loop reconstruction (the scout scan's and step III's): its images, measurement
time and figures, the benchmark's anytime curve. The Gymnasium
environment, ``ctgym run`` and every baseline drive this same object.

Each attempt goes: robot.pose -> robot.move (unreachable / hardware failure) -> the real pose
the arm reaches (pose error) -> physics.simulate at raw detector resolution -> calibration on
the raw image (calibration failure) -> binned image and calibrated geometry into the pool.

Randomness: hardware faults are drawn from the episode's generator. The pose error and the
photon noise of an image are drawn from a generator seeded by (sample, direction, roll,
``noise_seed``), so an image is a fixed function of the sample, the pose and the noise seed --
like a recorded data set -- and a measurement cache shared across episodes changes speed, never
results. ``noise_seed`` 0 (the default of ``physics.noise_seed``) is the recorded realisation;
any other value draws another realisation of the same noise and pose error.

A scout scan that acquires no image, or whose first ``SCOUT_PROBE`` imaged poses all fail
calibration, raises ``CtGymError`` naming how many poses failed and the most common reason.

The scout scan is replayed where it can be: with no hardware faults (``robot.
hardware_failure_prob`` 0) and its motion planner seeded by the scout pixel (with the pose table,
by the move's two configurations), not by the episode, the whole scan -- poses, images,
reconstruction, scores -- is a fixed function of the sample, the noise seed and the config. Its
result (``ScoutState``) is then kept in the measurement cache under ``scout_key()`` and restored
by later sessions on the same sample, which advance the episode's generator as the scan's moves
would have, so a replayed episode is the live one.
"""

from __future__ import annotations

import copy
import hashlib
import re
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np
import torch

from ctgym.cache import LRUCache
from ctgym.calibration import calibrated_or_commanded
from ctgym.config import Config, config_hash, torch_device
from ctgym.ct.physics import bin_measurement, ground_truth_volume, simulate
from ctgym.ct.reconstruct import IncrementalCG, reconstruct
from ctgym.ct.score import l0_counts, l0_scores
from ctgym.ct.segment import segment, segmentation_regions
from ctgym.errors import CalibrationError, CtGymError, SampleError
from ctgym.geometry import BEAM_AXIS, ConeBeamGeometry, VolumeGeometry
from ctgym.metrics import QualityMasks, quality_masks, reconstruction_quality, reference_quality
from ctgym.reference import reference_nside, reference_reconstruction
from ctgym.robot import RobotCell
from ctgym.samples import Sample
from ctgym.sphere import Outcome, ScoreMap

__all__ = [
    "PHASES",
    "SCOUT_PROBE",
    "SCOUT_PROJECTORS",
    "Acquired",
    "AcquisitionSession",
    "FinalEvaluation",
    "LoopUpdate",
    "PoseRecord",
    "SampleReference",
    "ScoutState",
    "StepResult",
]

SCOUT_PROJECTOR_BYTES = 512 << 20
"""Bound on ``SCOUT_PROJECTORS``: about four samples' scout matrices at ``fast``."""
SCOUT_PROJECTORS = LRUCache(max_bytes=SCOUT_PROJECTOR_BYTES, sizeof=lambda ops: sum(op.kept_bytes() for op in ops))
"""The loop solver's projectors (with their sparse matrices) of the stored scout scans restored in
this process, by scout key and device: a reset on a sample seen before reuses them."""
SCOUT_PROBE = 8  # the scout gives up when this many imaged poses in a row fail calibration from its start
PHASES = ("reference", "ik", "motion", "image", "restore", "reconstruct", "rescore", "quality")
"""The phases ``AcquisitionSession.timings`` times: the sample's truth and masks (built or read),
the IK, the motion plan, the image (served or simulated and calibrated), the scout's restore from
the cache, the reconstruction update, the re-scoring and the loop quality."""


@dataclass
class PoseRecord:
    """One attempted pose: where, what happened, what it cost."""

    phase: str  # "scout" or "loop"
    pixel: int  # pixel on the sphere of its phase (coarse for scout, dense for loop)
    dense_pixel: int  # the dense pixel holding the direction
    direction: tuple[float, float, float]
    outcome: Outcome
    roll_rad: float | None = None
    q: tuple[float, ...] | None = None
    move_s: float = 0.0
    exposure_s: float = 0.0
    score: float | None = None
    reprojection_px: float | None = None
    pool_index: int | None = None
    failure: str | None = None  # why a calibration failed (the CalibrationError's message)


class Acquired(NamedTuple):
    """What the pool keeps of one acquired image."""

    loop_image: torch.Tensor  # (rows_l, cols_l) -log, binned for the loop reconstruction
    loop_weight: torch.Tensor  # (rows_l, cols_l) statistical weight (normalised counts)
    final_image: torch.Tensor  # (rows, cols) -log at the scanner's binning
    final_weight: torch.Tensor
    loop_geom: ConeBeamGeometry  # one view, calibrated (or commanded if calibration is off)
    final_geom: ConeBeamGeometry
    true_geom: ConeBeamGeometry  # one view at the real pose, scanner binning (for diagnostics)

    def to(self, device) -> Acquired:
        """This entry with its images and weights on ``device`` (itself where they are already)."""
        tensors = {f: getattr(self, f).to(device) for f in self._fields if f.endswith(("_image", "_weight"))}
        return self._replace(**tensors)


class FinalEvaluation(NamedTuple):
    """The final reconstruction of an episode and its figures against the ground truth."""

    volume: torch.Tensor  # (nz, ny, nx) 1/mm, on the final grid
    metrics: dict  # name -> float | None, and "missing": {name: reason}; see ctgym.metrics


LOOP_FIGURES = ("quality", "streak", "quality_ref", "streak_ref")
"""The loop figures a step's update computes (``AcquisitionSession.loop_figures``), in ``StepResult``'s order."""


class StepResult(NamedTuple):
    outcome: Outcome
    record: PoseRecord
    quality: float | None  # loop-reconstruction quality after the step (None if not acquired)
    streak: float | None = None  # its streak figure, 1/mm (None if not acquired or not defined on the grid)
    quality_ref: float | None = None  # the same two against the reference reconstruction x_ref
    streak_ref: float | None = None

    def figures(self) -> dict:
        """The loop figures this step computed, by name (``{}`` where it made no update)."""
        return {name: getattr(self, name) for name in LOOP_FIGURES if getattr(self, name) is not None}


class LoopUpdate(NamedTuple):
    """One update of the loop reconstruction (the scout scan's, then each of step III's): how many
    images it holds, the measurement time when its last image was acquired (s) and its figures
    (:meth:`AcquisitionSession.loop_figures`)."""

    n_images: int
    time_s: float
    figures: dict


class ScoutState(NamedTuple):
    """Everything a finished scout scan leaves in a session (see the module docstring)."""

    records: list  # [PoseRecord]
    items: list  # [Acquired], the pool
    q: np.ndarray  # (7,) where the arm stopped
    measurement_time_s: float
    n_moves: int  # RobotCell.move calls (three draws of the episode's generator each)
    volume: torch.Tensor  # (nz, ny, nx) loop reconstruction
    recon: dict | None  # IncrementalCG.state() (method "cg")
    coarse: ScoreMap
    dense: ScoreMap
    segmentation: object


class SampleReference(NamedTuple):
    """What the quality figures of one sample compare against: a fixed function of the sample,
    the grids, the physics and the cell, kept in the measurement cache under ``reference_key()``."""

    truth_loop: torch.Tensor  # (nz, ny, nx) 1/mm, the ground truth on the loop grid
    masks_loop: QualityMasks  # ctgym.metrics.quality_masks on the loop grid
    masks_final: QualityMasks  # and on the final grid
    x_ref_loop: torch.Tensor  # (nz, ny, nx) 1/mm, the reference reconstruction (ctgym.reference) on the loop grid

    def to(self, device) -> SampleReference:
        """This reference with its volumes on ``device``."""
        return self._replace(truth_loop=self.truth_loop.to(device), x_ref_loop=self.x_ref_loop.to(device))


def _stable_seed(*parts) -> int:
    """A 64-bit seed that is a fixed function of ``parts`` (their ``repr``)."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little")


@dataclass
class _Pool:
    items: list[Acquired] = field(default_factory=list)

    def stack(
        self, kind: str, start: int = 0, stop: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, ConeBeamGeometry]:
        """Images, weights ``(N, rows, cols)`` and geometry of ``items[start:stop]``."""
        items = self.items[start:stop]
        images = torch.stack([getattr(a, f"{kind}_image") for a in items])  # (N, rows, cols)
        weights = torch.stack([getattr(a, f"{kind}_weight") for a in items])
        geom = ConeBeamGeometry.concatenate([getattr(a, f"{kind}_geom") for a in items])
        return images, weights, geom


class AcquisitionSession:
    """One episode of robotic CT acquisition on one sample.

    Args:
        config: the run's configuration.
        sample: the sample on its holder.
        rng: the episode's generator; every random draw (faults, pose errors, noise) comes
            from it, so the same seed gives the same episode.
        robot: a ``RobotCell`` to reuse across episodes (built from ``config`` if omitted).
        measurement_cache: optional dict shared by sessions of the same config; maps (sample,
            direction, roll, noise seed) to the image an attempt produced, so training re-uses
            images.
        noise_seed: the noise realisation (default ``config.physics.noise_seed``); 0 is the
            recorded one, see the module docstring.

    Raises:
        SampleError: the sample's region holds no voxel of the loop or final reconstruction grid.
        ConfigError: ``config.device`` is not available on this machine.
    """

    def __init__(
        self,
        config: Config,
        sample: Sample,
        rng: np.random.Generator,
        *,
        robot: RobotCell | None = None,
        measurement_cache: dict | None = None,
        noise_seed: int | None = None,
    ):
        self.config = config
        self.sample = sample
        self.rng = rng
        self.device = torch_device(config)
        self.scanner = config.scanner.setup()
        self.robot = robot if robot is not None else RobotCell(config)
        self.loop_vol: VolumeGeometry = config.recon.loop_geometry()
        self.final_vol: VolumeGeometry = config.recon.final_geometry()
        self._cache = measurement_cache
        self._sample_key = sample.key
        # Wall seconds spent per phase of PHASES, scout and loop together; read by scripts/bench_env.py.
        self.timings: Counter[str] = Counter()
        with self._timed("reference"):
            self.reference = self._sample_reference()
        self.noise_seed = int(config.physics.noise_seed if noise_seed is None else noise_seed)
        if self.noise_seed < 0:
            raise ValueError(f"noise_seed must be a non-negative integer, got {noise_seed!r}")
        self.coarse = ScoreMap(config.sphere.scout_nside)
        self.dense: ScoreMap | None = None
        self.records: list[PoseRecord] = []
        self.pool = _Pool()
        self.volume: torch.Tensor | None = None  # (nz, ny, nx) loop reconstruction
        self._recon: IncrementalCG | None = None  # its solver state (method "cg")
        self.q = np.asarray(self.robot.home_q, dtype=np.float64)
        self.measurement_time_s = 0.0
        self.segmentation = None  # the latest Segmentation of the loop reconstruction
        self._segment_regions = None
        self._n_moves = 0
        self.scout_replayed = False  # the scout scan was restored from the measurement cache
        self._pending: list[PoseRecord] = []  # acquired loop poses awaiting update()
        self._pending_time_s = 0.0  # the measurement time when the last pending pose was acquired
        self.updates: list[LoopUpdate] = []  # every update of the loop reconstruction, in order

    @contextmanager
    def _timed(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] += time.perf_counter() - t0

    # ------------------------------------------------------------------ attempts
    @property
    def n_acquired(self) -> int:
        return len(self.pool.items)

    def arm_direction(self) -> np.ndarray:
        """``(3,)`` unit beam direction, in the sample frame, of the arm where it stands (joints ``q``)."""
        rotation, _ = self.robot.sample_pose(self.q)  # sample -> lab
        return rotation.T @ BEAM_AXIS

    def _attempt(self, direction: np.ndarray, phase: str, pixel: int, dense_pixel: int) -> PoseRecord:
        """Plan, move, image and calibrate one direction; append its record."""
        cfg = self.config
        record = PoseRecord(
            phase, int(pixel), int(dense_pixel), tuple(float(x) for x in direction), Outcome.UNREACHABLE
        )
        self.records.append(record)
        with self._timed("ik"):
            solution = self.robot.pose(direction, self.q)
        if solution is None:
            return record
        # The scout's planner is seeded by its pixel, so that the scan does not depend on the
        # episode (a move to a pose-table entry is seeded by its two configurations instead).
        planner_seed = _stable_seed("scout", int(pixel)) if phase == "scout" else None
        with self._timed("motion"):
            move = self.robot.move(self.q, solution, self.rng, planner_seed=planner_seed)
        self._n_moves += 1
        if move is None:  # no collision-free path to any valid roll
            return record
        solution = move.solution  # the roll really moved to
        record.roll_rad = float(solution.roll_rad)
        record.move_s = float(move.motion_s)
        self.measurement_time_s += record.move_s
        self.q = np.asarray(move.path[-1], dtype=np.float64)  # where the arm stopped, failed or not
        if move.failed:
            record.outcome = Outcome.HARDWARE_FAILURE
            return record
        record.q = tuple(float(x) for x in solution.q)
        record.exposure_s = cfg.robot.exposure_s
        self.measurement_time_s += record.exposure_s

        key = (self._sample_key, tuple(np.round(direction, 9)), round(float(solution.roll_rad), 9))
        if self.noise_seed:  # seed 0 keeps the key (and so the images) of the recorded realisation
            key = (*key, self.noise_seed)
        with self._timed("image"):
            hit = self._cache.get(key) if self._cache is not None else None
            if hit is None:
                hit = self._image(solution, key)
                if self._cache is not None:
                    self._cache[key] = hit
        acquired, reprojection_px, failure = hit
        record.reprojection_px = reprojection_px
        if acquired is None:
            record.outcome = Outcome.CALIBRATION_FAILURE
            record.failure = failure
            return record
        self.pool.items.append(acquired)
        record.outcome = Outcome.ACQUIRED
        record.pool_index = self.n_acquired - 1
        return record

    def _image(self, solution, key) -> tuple[Acquired | None, float | None, str | None]:
        """Simulate and calibrate the image of a pose: ``(acquired, reprojection px, None)``, or
        ``(None, None, reason)`` on a calibration failure."""
        cfg = self.config
        rng = np.random.default_rng(_stable_seed(*key))
        rot_real, t_real = self.robot.real_pose(solution, rng)
        raw_geom = self.scanner.geometry(rot_real, t_real, binning=1)
        measurement = simulate(self.sample, raw_geom, cfg, rng)
        try:
            cal = calibrated_or_commanded(
                measurement.projections[0].cpu().numpy(),
                self.sample,
                self.scanner,
                solution.rotation,
                solution.translation_mm,
                cfg.calibration,
                physics=cfg.physics,
            )
        except CalibrationError as exc:
            return None, None, str(exc)
        rot_used, t_used = cal.rotation, cal.translation_mm
        reprojection_px = float(cal.reprojection_px) if cal.calibrated else None

        b_final = self.scanner.binning
        b_loop = b_final * cfg.recon.loop_binning
        final_m = bin_measurement(measurement, b_final)
        loop_m = bin_measurement(measurement, b_loop) if b_loop != b_final else final_m
        acquired = Acquired(
            loop_image=loop_m.projections[0].to(self.device),
            loop_weight=loop_m.weights()[0].to(self.device),
            final_image=final_m.projections[0].to(self.device),
            final_weight=final_m.weights()[0].to(self.device),
            loop_geom=self.scanner.geometry(rot_used, t_used, binning=b_loop),
            final_geom=self.scanner.geometry(rot_used, t_used, binning=b_final),
            true_geom=self.scanner.geometry(rot_real, t_real, binning=b_final),
        )
        return acquired, reprojection_px, None

    # ------------------------------------------------------------------ scout (I, II)
    def scout(self, progress=None) -> None:
        """Attempt every coarse direction, reconstruct, segment, score, initialise the dense map."""
        if self.records:
            raise RuntimeError("scout() runs once, at the start of a session")
        key = self.scout_key()
        with self._timed("restore"):
            stored = self._cache.get(key) if key is not None and self._cache is not None else None
            if stored is not None:
                self._restore_scout(stored, key)
        if stored is not None:
            if progress is not None:
                for rec in self.records:
                    progress(rec)
        else:
            self._scout_live(progress)
            if key is not None and self._cache is not None:
                self._cache[key] = self._scout_state()
        with self._timed("quality"):
            self.updates.append(LoopUpdate(self.n_acquired, self.measurement_time_s, self.loop_figures()))

    def scout_key(self) -> tuple | None:
        """The cache key of this session's scout scan, or ``None`` where it cannot be replayed
        (hardware faults on: the scan then depends on the episode's generator)."""
        cfg = self.config
        if cfg.robot.hardware_failure_prob > 0:
            return None
        parts = (cfg.scanner, cfg.physics, cfg.robot, cfg.calibration, cfg.recon, cfg.sphere, cfg.device)
        if cfg.robot.pose_table:  # the scan's poses and moves: the table's and its plans' (their key)
            self.robot.pose_table()
            parts = (*parts, self.robot.plans.key)
        return ("scout", self._sample_key, self.noise_seed, config_hash(*parts))

    def _scout_state(self) -> ScoutState:
        return ScoutState(
            records=copy.deepcopy(self.records),
            items=list(self.pool.items),
            q=self.q.copy(),
            measurement_time_s=self.measurement_time_s,
            n_moves=self._n_moves,
            volume=self.volume.clone(),
            recon=self._recon.state() if self._recon is not None else None,
            coarse=copy.deepcopy(self.coarse),
            dense=copy.deepcopy(self.dense),
            segmentation=self.segmentation,
        )

    def _restore_scout(self, state: ScoutState, key: tuple) -> None:
        """Continue from a stored scout scan as if it had just run (the episode's generator too).
        The loop solver's projectors of a scan restored before in this process are reused
        (``SCOUT_PROJECTORS``), so its matrices are not built again."""
        self.records = copy.deepcopy(state.records)
        self.pool.items = [a.to(self.device) for a in state.items]
        self.q = np.array(state.q, dtype=np.float64)
        self.measurement_time_s = float(state.measurement_time_s)
        self._n_moves = int(state.n_moves)
        self.robot.skip_move_draws(self.rng, state.n_moves)
        rc = self.config.recon
        if state.recon is not None:
            ops_key = (key, str(self.device))
            ops = SCOUT_PROJECTORS.get(ops_key)
            self._recon = IncrementalCG.from_state(
                state.recon, self.loop_vol, self.device, tikhonov=rc.tikhonov, projectors=ops
            )
            if ops is None:
                SCOUT_PROJECTORS.put(ops_key, self._recon.projectors())
            self.volume = self._recon.x.clone()
        else:
            self.volume = state.volume.to(self.device).clone()
        self.coarse = copy.deepcopy(state.coarse)
        self.dense = copy.deepcopy(state.dense)
        self.segmentation = state.segmentation
        self.scout_replayed = True

    def _scout_live(self, progress) -> None:
        sph = self.config.sphere
        directions = self.coarse.directions()  # (npix_coarse, 3)
        dense_pixels = ScoreMap(sph.loop_nside).pixel_of(directions)
        for pix, (direction, dense_pix) in enumerate(zip(directions, dense_pixels, strict=True)):
            rec = self._attempt(direction, "scout", pix, int(dense_pix))
            self.coarse.set_outcome(pix, rec.outcome)
            if progress is not None:
                progress(rec)
            failed = [r for r in self.records if r.outcome == Outcome.CALIBRATION_FAILURE]
            if not self.n_acquired and len(failed) >= SCOUT_PROBE:
                self._scout_failed(len(directions), stopped=True)
        if not self.n_acquired:
            self._scout_failed(len(directions), stopped=False)
        with self._timed("reconstruct"):
            self._update_reconstruction(self.config.recon.iterations)
        with self._timed("rescore"):
            self._rescore()
        self.dense = ScoreMap.from_coarse(self.coarse, sph.loop_nside, unreachable=sph.unreachable)
        for rec in self.records:
            self.dense.set_outcome(rec.dense_pixel, rec.outcome)
        self._write_scores()

    def _scout_failed(self, n_directions: int, *, stopped: bool) -> None:
        """Raise ``CtGymError``: the scout scan acquired no image to reconstruct from."""
        counts = Counter(Outcome(r.outcome).name.lower() for r in self.records)
        heads = [r.failure.split(" (")[0] for r in self.records if r.failure]  # the message without its details
        reasons = Counter(re.sub(r"\d+(\.\d+)?", "N", h) for h in heads)  # grouped, numbers aside
        seen = ", ".join(f"{n} {name.replace('_', ' ')}" for name, n in counts.most_common())
        where = f"the first {len(self.records)} of {n_directions}" if stopped else f"all {n_directions}"
        msg = (
            f"the scout scan of sample {self.sample.name!r} acquired no image to reconstruct from: "
            f"{where} scout poses failed ({seen})"
        )
        if reasons:
            reason, n = reasons.most_common(1)[0]
            example = next(h for h in heads if re.sub(r"\d+(\.\d+)?", "N", h) == reason)
            msg += f"; most common calibration failure ({n} of {len(heads)}): {example}"
            msg += (
                "; check physics.photons_per_pixel, the detector's pixel size against the holder's spheres, "
                "or set calibration.enabled: false"
            )
        elif counts.get("unreachable"):
            msg += "; the arm reached no scout direction (check robot.isocentre_m and robot.flange_to_sample_mm)"
        raise CtGymError(msg)

    # ------------------------------------------------------------------ loop (III)
    def step(self, dense_pixel: int, *, update: bool = True) -> StepResult:
        """Attempt one dense pixel; if it was acquired, run the update of step III (``update``)
        or leave it pending for the next :meth:`update` (the figures are then ``None``)."""
        if self.dense is None:
            raise RuntimeError("call scout() before step()")
        pix = int(dense_pixel)
        if not (0 <= pix < self.dense.npix):
            raise ValueError(f"pixel {dense_pixel} is outside the dense sphere (0 <= pixel < {self.dense.npix})")
        if self.dense.attempted[pix]:
            raise ValueError(f"pixel {pix} was already attempted")
        rec = self._attempt(self.dense.direction(pix), "loop", pix, pix)
        self.dense.set_outcome(pix, rec.outcome)
        figures = {}
        if rec.outcome == Outcome.ACQUIRED:
            self._pending.append(rec)
            self._pending_time_s = self.measurement_time_s
            if update:
                figures = self.update()
        return StepResult(rec.outcome, rec, *(figures.get(k) for k in LOOP_FIGURES))

    @property
    def n_pending(self) -> int:
        """Acquired loop images not yet in the loop reconstruction and the scores."""
        return len(self._pending)

    def update(self) -> dict:
        """Step III for the images acquired since the last update: the loop reconstruction's
        ``recon.loop_iterations`` warm-started iterations over the whole pool, the re-scoring, each
        pending pose's disc update (in the order acquired), and the loop figures
        (:meth:`loop_figures`, also kept in ``updates``). ``{}`` when nothing is pending."""
        if not self._pending:
            return {}
        with self._timed("reconstruct"):
            self._update_reconstruction(self.config.recon.loop_iterations)
        with self._timed("rescore"):
            self._rescore()
        r_rad = np.radians(self.config.sphere.r_deg)
        for rec in self._pending:
            self.dense.disc_update(rec.pixel, rec.score, r_rad)
        self._pending = []
        with self._timed("quality"):
            figures = self.loop_figures()
        self.updates.append(LoopUpdate(self.n_acquired, self._pending_time_s, figures))
        return figures

    def _update_reconstruction(self, iterations: int) -> None:
        """Warm-started iterations on the whole pool; CG carries its state, so each update only
        projects the new images before the iterations (see ``IncrementalCG``)."""
        rc = self.config.recon
        if rc.method != "cg":
            images, weights, geom = self.pool.stack("loop")
            self.volume = reconstruct(
                images,
                self.loop_vol,
                geom,
                iterations=iterations,
                method=rc.method,
                tikhonov=rc.tikhonov,
                weights=weights if rc.weighted else None,
                x0=self.volume,
            )
            return
        if self._recon is None:
            self._recon = IncrementalCG(self.loop_vol, self.device, tikhonov=rc.tikhonov)
        images, weights, geom = self.pool.stack("loop", start=self._recon.n_views)
        self._recon.add_views(images, geom, weights if rc.weighted else None)
        self.volume = self._recon.solve(iterations).clone()

    def _rescore(self) -> None:
        """Segment the loop reconstruction and re-score every acquired pose in one projection."""
        sph = self.config.sphere
        seg = segment(
            self.volume,
            self.sample,
            self.loop_vol,
            min_fraction=sph.segment_min_fraction,
            n_thresholds=sph.segment_thresholds,
            regions=self._regions(),
        )
        if not seg.volume.any():  # nothing absorbs: every pose scores 0, no projection needed
            scores = np.zeros(len(self.pool.items), dtype=np.int64)
        elif self._recon is not None and self._recon.n_views == self.n_acquired:
            # the solver's projectors hold every pool view planned already (sparse matrices on the CPU)
            scores = l0_counts(self._recon.project(seg.volume), seg.volume, self.loop_vol)
        else:
            _, _, geom = self.pool.stack("loop")
            scores = l0_scores(seg.volume, self.loop_vol, geom)
        for rec in self.records:
            if rec.pool_index is not None:
                rec.score = float(scores[rec.pool_index])
        self.segmentation = seg
        self._write_scores()

    def _write_scores(self) -> None:
        """Put the acquired poses' current scores into the coarse and dense maps."""
        acquired = [r for r in self.records if r.score is not None]
        scout = [r for r in acquired if r.phase == "scout"]
        if scout:
            self.coarse.set_scores([r.pixel for r in scout], [r.score for r in scout])
        if self.dense is not None and acquired:
            self.dense.set_scores([r.dense_pixel for r in acquired], [r.score for r in acquired])

    def _regions(self):
        if self._segment_regions is None:
            self._segment_regions = segmentation_regions(self.sample, self.loop_vol, device=self.device)
        return self._segment_regions

    # ------------------------------------------------------------------ quality
    def reference_key(self) -> tuple:
        """The cache key of this session's ``SampleReference``: everything its truth, masks and
        reference reconstructions depend on (the cell enters through its reachability map)."""
        cfg = self.config
        parts = (cfg.recon, cfg.physics, cfg.scanner, self.robot.cache_key(), reference_nside(cfg), cfg.device)
        return ("reference", self._sample_key, config_hash(*parts))

    def _sample_reference(self) -> SampleReference:
        """The sample's truth, masks and reference reconstructions, from the measurement cache or
        built (and cached).

        Raises ``SampleError`` where the sample is not resolved on a grid (``_check_resolved``)."""
        key = self.reference_key()
        ref = self._cache.get(key) if self._cache is not None else None
        if ref is None:
            masks = [quality_masks(self.sample, g) for g in (self.loop_vol, self.final_vol)]
            _check_resolved(self.sample, (self.loop_vol, self.final_vol), masks)
            truth = ground_truth_volume(self.sample, self.loop_vol, self.config.physics)
            x_ref = reference_reconstruction(self.sample, self.config, "loop", cell=self.robot, device=self.device)
            ref = SampleReference(torch.as_tensor(truth, device=self.device), *masks, x_ref)
            if self._cache is not None:
                self._cache[key] = ref
            return ref
        _check_resolved(self.sample, (self.loop_vol, self.final_vol), (ref.masks_loop, ref.masks_final))
        return ref.to(self.device)

    def loop_quality(self) -> float:
        """The headline ``quality`` of ``ctgym.metrics`` for the loop reconstruction on the loop grid.

        ``1 - RMSE / RMS(truth)`` over the non-absorber sample region (1 = perfect); 0 before
        the first image. Raises ``CtGymError`` where it cannot be computed (its reason).
        """
        if self.volume is None:
            return 0.0
        return self.loop_figures()["quality"]

    def loop_figures(self) -> dict:
        """The figures of ``ctgym.metrics`` (no SSIM) for the loop reconstruction on the loop grid,
        against the truth and (``*_ref``) against the reference reconstruction.

        ``quality`` and ``quality_ref`` are always floats; ``streak`` and ``streak_ref`` (1/mm)
        are ``None`` where the grid has no interior or shell voxel. Raises ``CtGymError`` before
        the first image, or where a quality cannot be computed (its reason).
        """
        if self.volume is None:
            raise CtGymError("no loop reconstruction yet: run scout() first")
        ref = self.reference
        q = reconstruction_quality(self.volume, ref.truth_loop, self.sample, self.loop_vol, masks=ref.masks_loop)
        r = reference_quality(self.volume, ref.x_ref_loop, self.sample, self.loop_vol, masks=ref.masks_loop)
        figures = {**q, **r, "missing": {**q["missing"], **r["missing"]}}
        for name in ("quality", "quality_ref"):
            if figures[name] is None:
                raise CtGymError(f"loop {name} of sample {self.sample.name!r}: {figures['missing'][name]}")
        return figures

    @cached_property
    def truth_rms(self) -> float:
        """``RMS(truth)`` over the non-absorber sample region of the loop grid, 1/mm: the scale of
        ``quality`` (``1 - RMSE / RMS(truth)``) and of the reward's streak term. Fixed for the
        session (its ``reference`` is), so computed once, not at every step's reward."""
        return self._region_rms(self.reference.truth_loop)

    @cached_property
    def final_reference(self) -> torch.Tensor:
        """``(nz, ny, nx)`` 1/mm, the reference reconstruction on the final grid (``ctgym.reference``):
        built (or read from the disk cache) the first time the final figures need it."""
        return reference_reconstruction(self.sample, self.config, "final", cell=self.robot, device=self.device)

    @cached_property
    def reference_rms(self) -> float:
        """``RMS(x_ref)`` over the same region, 1/mm: the scale of ``quality_ref``, as ``truth_rms`` of ``quality``."""
        return self._region_rms(self.reference.x_ref_loop)

    def _region_rms(self, volume: torch.Tensor) -> float:
        """RMS of a loop-grid volume over the sample's non-absorber region, 1/mm."""
        return float(np.sqrt(np.mean(volume.double().cpu().numpy()[self.reference.masks_loop.region] ** 2)))

    def final_reconstruction(self, iterations: int | None = None, n_images: int | None = None) -> torch.Tensor:
        """Reconstruct the whole pool (its first ``n_images``, in the order acquired, where given)
        on the final grid with the full CG iterations."""
        images, weights, geom = self.pool.stack("final", stop=n_images)
        rc = self.config.recon
        return reconstruct(
            images,
            self.final_vol,
            geom,
            iterations=iterations or rc.iterations,
            method=rc.method,
            tikhonov=rc.tikhonov,
            weights=weights if rc.weighted else None,
        )

    def evaluate_final(self, *, with_ssim: bool = True, n_images: int | None = None) -> FinalEvaluation:
        """The final reconstruction of the pool (of its first ``n_images``, scout included, where
        given: what an episode with that budget would have reconstructed) and its quality figures
        on the final grid.

        ``metrics`` holds every name of ``ctgym.metrics.REFERENCE_METRIC_NAMES`` and
        ``METRIC_NAMES`` (the SSIMs only with ``with_ssim``), each a float or ``None``, and
        ``"missing"``: ``{name: reason}``.
        """
        if n_images is not None and not 1 <= n_images <= self.n_acquired:
            raise ValueError(f"n_images must be 1 to the {self.n_acquired} images acquired, got {n_images}")
        volume = self.final_reconstruction(n_images=n_images)
        truth = ground_truth_volume(self.sample, self.final_vol, self.config.physics)
        ref = self.reference
        r = reference_quality(
            volume, self.final_reference, self.sample, self.final_vol, with_ssim=with_ssim, masks=ref.masks_final
        )
        q = reconstruction_quality(
            volume, truth, self.sample, self.final_vol, with_ssim=with_ssim, masks=ref.masks_final
        )
        return FinalEvaluation(volume, {**r, **q, "missing": {**r["missing"], **q["missing"]}})


def _check_resolved(sample: Sample, grids, masks) -> None:
    """``SampleError`` if the sample's content is smaller than one voxel of a grid on every axis,
    or leaves the quality figures' non-absorber region empty there (``masks``, one per grid)."""
    lo = np.min([p.shape.bounds()[0] for p in sample.parts if p.role == "sample"], axis=0)
    hi = np.max([p.shape.bounds()[1] for p in sample.parts if p.role == "sample"], axis=0)
    size = hi - lo
    for grid, m in zip(grids, masks, strict=True):
        voxel = max(grid.voxel_size)
        if np.all(size < voxel) or not m.region.any():
            raise SampleError(
                f"sample {sample.name!r} is too small for the reconstruction grid: its content spans "
                f"{size[0]:.3g} x {size[1]:.3g} x {size[2]:.3g} mm (x, y, z), under one voxel of the "
                f"{' x '.join(map(str, grid.shape))} grid of {voxel:.3g} mm voxels; the grid resolves samples "
                f"that span at least one voxel ({voxel:.3g} mm) on some axis"
            )
