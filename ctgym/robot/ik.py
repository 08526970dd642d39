"""Pose solving: joint angles that put the sample at the isocentre in a commanded orientation.

A viewing direction ``d`` (the beam direction seen from the sample, HEALPix) fixes the sample
orientation up to a roll about the beam; ``rotation_from_direction(d, roll)`` gives it. For each
direction :class:`PoseSolver` tries ``n_rolls`` evenly spaced rolls and, per roll, up to
``n_seeds`` seeds, and runs mink's differential IK (``FrameTask`` on the ``sample`` site, a light
``PostureTask`` toward the seed, ``ConfigurationLimit``; solver ``daqp``) to convergence. A result
is valid only if (checked on the final configuration by forward kinematics, not trusted from the
solver): position error <= 0.1 mm, orientation error <= 0.05 deg, inside the joint limits, no
penetrating contact (arm vs scene, non-adjacent links, sample and holder vs scene and arm), and
no arm geom in the X-ray beam (exact convex distance to the beam pyramid, ``Scene.beam_intruders``).

Speed (a solve is the unit the environment and the reachability map pay for):

* Rigid pre-check, no IK: link 7, the hand, the fingers, the stem and the sample are rigid with
  the sample, so a (direction, roll) fixes where they are. Those geoms are placed at the target
  and tested against the beam and the scene first; a roll that fails is never solved. A direction
  whose holder axis runs along the beam fails this for every roll, cheaply.
* Joint-7 alignment of every seed: turning joint 7 turns the sample about the holder axis, so
  the seed's joint 7 is first set (in closed form) to the angle that best matches the target's
  turn about that axis. Neighbouring directions on a HEALPix ring differ mostly by such a turn,
  which makes the previous solution an almost exact seed.
* Seeds: ``q_start`` (the caller's current configuration: a warm start) first, then the fixed
  seeds of :data:`SEED_CONFIGURATIONS` (derived in :mod:`ctgym.robot.seeds`), sorted by how
  close they come to the target once joint 7 is aligned.
* Rolls are tried nearest first: by the rotation from the pose at ``q_start`` (short moves),
  else by the best aligned fixed seed (fast convergence).
* ``CollisionAvoidanceLimit`` (mink; arm vs scene, non-adjacent links, sample vs scene and
  arm) enters only when the plain solution from a seed collides: the IK is then re-run from that
  seed with the limit, which keeps the common collision-free case cheap.
* Stagnating IK runs are abandoned early.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mink
import mujoco
import numpy as np

from ctgym.cache import LRUCache
from ctgym.errors import RobotError
from ctgym.geometry import rotation_from_direction
from ctgym.robot.scene import EXCLUDED_LINK_PAIRS, Scene
from ctgym.robot.seeds import SEED_CONFIGURATIONS

__all__ = [
    "ORIENTATION_TOL_DEG",
    "POSITION_TOL_MM",
    "SEED_CONFIGURATIONS",
    "PoseCheck",
    "PoseSolution",
    "PoseSolver",
]

POSITION_TOL_MM = 0.1
ORIENTATION_TOL_DEG = 0.05


@dataclass(frozen=True, eq=False)
class PoseSolution:
    """A valid arm configuration for a viewing direction.

    Attributes:
        direction: ``(3,)`` unit beam direction in the sample frame.
        roll_rad: roll about the beam used, rad.
        q: ``(7,)`` joint angles, rad.
        rotation: ``(3, 3)`` commanded sample -> lab rotation (scanner frame).
        translation_mm: ``(3,)`` commanded sample origin in the lab (zero: the isocentre).
        position_error_mm, orientation_error_deg: of ``q``'s forward kinematics vs the command.
    """

    direction: np.ndarray
    roll_rad: float
    q: np.ndarray
    rotation: np.ndarray
    translation_mm: np.ndarray
    position_error_mm: float = 0.0
    orientation_error_deg: float = 0.0

    def __post_init__(self):
        for name in ("direction", "q", "rotation", "translation_mm"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


@dataclass(frozen=True)
class PoseCheck:
    """Why a configuration is or is not a valid acquisition pose."""

    position_error_mm: float
    orientation_error_deg: float
    within_limits: bool
    contacts: tuple = field(default_factory=tuple)
    beam_intruders: tuple = field(default_factory=tuple)

    @property
    def valid(self) -> bool:
        return (
            self.position_error_mm <= POSITION_TOL_MM
            and self.orientation_error_deg <= ORIENTATION_TOL_DEG
            and self.within_limits
            and not self.contacts
            and not self.beam_intruders
        )


def _rot_angle(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of ``r_a^T r_b``, rad."""
    return float(np.arccos(np.clip((np.sum(r_a * r_b) - 1.0) / 2.0, -1.0, 1.0)))


class PoseSolver:
    """IK with roll and seed search over one :class:`Scene`.

    Args:
        scene: the compiled cell.
        n_rolls: rolls about the beam tried per direction, evenly spaced over 2 pi.
        n_seeds: IK seeds per roll (start configuration first, then fixed seeds).
        max_iters: IK iterations per seed.
    """

    # Internal convergence thresholds, 5x tighter than the validity tolerances, so a converged run
    # has been refined well past them before the forward-kinematics check.
    _POS_TOL_M = 2e-5
    _ORI_TOL_RAD = np.deg2rad(0.01)
    # A run is abandoned once, after STAG_START iterations, its error fell by less than
    # 1 - STAG_RATIO over the last STAG_LAG (converging runs are quadratic near the solution;
    # the cut's measured trade-off is in docs/robot.md).
    STAG_START, STAG_RATIO, STAG_LAG = 10, 0.6, 5

    def __init__(self, scene: Scene, n_rolls: int = 8, n_seeds: int = 3, max_iters: int = 40):
        if n_rolls < 1 or n_seeds < 1 or max_iters < 1:
            raise RobotError(f"n_rolls, n_seeds and max_iters must be >= 1, got {n_rolls}, {n_seeds}, {max_iters}")
        self.scene = scene
        self.n_rolls = int(n_rolls)
        self.n_seeds = int(n_seeds)
        self.max_iters = int(max_iters)
        m = scene.model
        self.model = m
        self.configuration = mink.Configuration(m)
        self.frame_task = mink.FrameTask("sample", "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-3)
        self.posture_task = mink.PostureTask(m, cost=1e-3)
        self.tasks = [self.frame_task, self.posture_task]
        self.limits_plain = [mink.ConfigurationLimit(m)]
        self.collision_limit = mink.CollisionAvoidanceLimit(
            m,
            self._collision_pairs(),
            gain=0.85,
            minimum_distance_from_collisions=0.003,
            collision_detection_distance=0.03,
        )
        self.limits_avoid = [self.limits_plain[0], self.collision_limit]
        self.data = mujoco.MjData(m)  # validation
        self._pre = mujoco.MjData(m)  # rigid pre-check
        self._fromto = np.zeros(6)
        self._lo = scene.joint_limits[:, 0]
        self._hi = scene.joint_limits[:, 1]
        self._seed_axes = np.array([a for a, _ in SEED_CONFIGURATIONS.values()], dtype=float)
        self._seed_axes /= np.linalg.norm(self._seed_axes, axis=1, keepdims=True)
        self._seed_qs = np.array([q for _, q in SEED_CONFIGURATIONS.values()], dtype=float)
        self._init_rigid()
        self.stats = {"ik_runs": 0, "ik_iters": 0, "prechecks": 0, "precheck_rejects": 0}
        self._candidate_cache = LRUCache(maxsize=_CANDIDATE_CACHE)

    # -- setup ------------------------------------------------------------------------------
    def _collision_pairs(self) -> list[tuple[list[int], list[int]]]:
        sc = self.scene
        m = self.model
        excluded = set()
        for a, b in EXCLUDED_LINK_PAIRS:
            ba = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, a)
            bb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)
            excluded.add(frozenset((ba, bb)))
        arm = [int(g) for g in sc.arm_geoms]
        pairs = []
        for i, ga in enumerate(arm):
            for gb in arm[i + 1 :]:
                if frozenset((m.geom_bodyid[ga], m.geom_bodyid[gb])) not in excluded:
                    pairs.append(([ga], [gb]))
        others = [int(g) for g in sc.scene_geoms] + [int(g) for g in sc.sample_geoms]
        for ga in arm:
            pairs.append(([ga], others))
        pairs.append(([int(g) for g in sc.sample_geoms], [int(g) for g in sc.scene_geoms]))
        return pairs

    def _init_rigid(self) -> None:
        """Poses of the geoms rigid with the sample, relative to the sample site."""
        sc = self.scene
        m = self.model
        d = self._pre
        sc.kinematics(d, np.zeros(7))
        link7 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link7")
        weld = m.body_weldid[link7]
        rigid_arm = [int(g) for g in sc.arm_geoms if m.body_weldid[m.geom_bodyid[g]] == weld]
        self._rigid_arm = np.array(rigid_arm, dtype=np.int32)
        self._rigid_all = np.concatenate([self._rigid_arm, sc.sample_geoms]).astype(np.int32)
        s_pos = d.site_xpos[sc.sample_site].copy()
        s_rot = d.site_xmat[sc.sample_site].reshape(3, 3).copy()
        self._rigid_pos = np.array([s_rot.T @ (d.geom_xpos[g] - s_pos) for g in self._rigid_all])  # (G, 3)
        self._rigid_rot = np.array([s_rot.T @ d.geom_xmat[g].reshape(3, 3) for g in self._rigid_all])  # (G, 3, 3)
        self._scene_geoms = [int(g) for g in sc.scene_geoms]

    # -- public -----------------------------------------------------------------------------
    def target(self, direction, roll_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(R_lab (3, 3), pos_world (3,) m, rot_world (3, 3))`` of a direction and roll at the isocentre."""
        r_lab = rotation_from_direction(direction, roll_rad)
        pos, rot = self.scene.target_world(r_lab, np.zeros(3))
        return r_lab, pos, rot

    def rolls(self) -> np.ndarray:
        """The rolls tried, rad, ``(n_rolls,)``."""
        return np.arange(self.n_rolls) * (2 * np.pi / self.n_rolls)

    def rigid_ok(self, pos: np.ndarray, rot: np.ndarray) -> bool:
        """Whether the parts rigid with the sample, placed at a target, clear the beam and the scene."""
        self.stats["prechecks"] += 1
        m = self.model
        d = self._pre
        xpos = pos + self._rigid_pos @ rot.T  # (G, 3)
        xmat = np.einsum("ij,gjk->gik", rot, self._rigid_rot).reshape(-1, 9)
        d.geom_xpos[self._rigid_all] = xpos
        d.geom_xmat[self._rigid_all] = xmat
        margin = self.scene.params.beam_margin_mm / 1000.0
        ft = self._fromto
        for g in self._rigid_arm:
            if mujoco.mj_geomDistance(m, d, self.scene.beam_geom, int(g), margin + 1e-3, ft) < margin:
                self.stats["precheck_rejects"] += 1
                return False
        for g in self._rigid_all:
            for s in self._scene_geoms:
                if mujoco.mj_geomDistance(m, d, s, int(g), 1e-3, ft) < 0:
                    self.stats["precheck_rejects"] += 1
                    return False
        return True

    def check(self, q, rotation_lab, translation_mm=(0.0, 0.0, 0.0)) -> PoseCheck:
        """Validate ``q`` against a commanded sample pose (lab ``R``, ``t`` mm) by forward kinematics."""
        sc = self.scene
        d = self.data
        q = np.asarray(q, dtype=float)
        sc.kinematics(d, q)
        r_lab, t_mm = sc.sample_pose_lab(d)
        pos_err = float(np.linalg.norm(t_mm - np.asarray(translation_mm, dtype=float)))
        ori_err = float(np.degrees(_rot_angle(r_lab, np.asarray(rotation_lab, dtype=float))))
        within = bool(np.all(q >= self._lo - 1e-9) and np.all(q <= self._hi + 1e-9))
        return PoseCheck(
            position_error_mm=pos_err,
            orientation_error_deg=ori_err,
            within_limits=within,
            contacts=tuple(sc.contacts(d)),
            beam_intruders=tuple(sc.beam_intruders(d)),
        )

    def solve(self, direction, q_start=None, max_solutions: int = 1, rolls=None) -> PoseSolution | None:
        """The best valid pose for ``direction`` (closest to ``q_start``), or ``None`` if none was found.

        Stops after ``max_solutions`` valid rolls were found (1: the first, fastest). ``rolls``
        (rad) replaces the evenly spaced rolls.
        """
        best = None
        best_cost = np.inf
        q_ref = None if q_start is None else np.asarray(q_start, dtype=float)
        for k, sol in enumerate(self.solutions(direction, q_start, rolls=rolls)):
            cost = 0.0 if q_ref is None else float(np.max(np.abs(sol.q - q_ref) / _VMAX))
            if cost < best_cost:
                best, best_cost = sol, cost
            if k + 1 >= max_solutions:
                break
        return best

    def solutions(self, direction, q_start=None, exclude_rolls=(), rolls=None):
        """Yield valid :class:`PoseSolution` s for ``direction``, one per roll, nearest roll first.

        ``rolls`` (rad) replaces the evenly spaced rolls; ``exclude_rolls`` are skipped.
        """
        d_vec = np.asarray(direction, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(d_vec)
        if not np.isfinite(norm) or norm == 0:
            raise RobotError(f"direction must be a non-zero finite 3-vector, got {direction!r}")
        d_vec = d_vec / norm
        if q_start is not None:
            q_start = np.asarray(q_start, dtype=float).reshape(7)
        roll_list = self.rolls() if rolls is None else np.asarray(rolls, dtype=float).reshape(-1)
        candidates = [
            c
            for c in self._candidates(d_vec, roll_list)
            if not any(abs(np.angle(np.exp(1j * (c[0] - r)))) < 1e-9 for r in exclude_rolls)
        ]
        if not candidates:
            return
        ref_rot = None
        if q_start is not None:
            self.scene.kinematics(self.data, q_start)
            ref_rot = self.data.site_xmat[self.scene.sample_site].reshape(3, 3).copy()
        ranked = []
        for roll, r_lab, pos, rot, fixed in candidates:
            seeds = fixed
            if q_start is not None:  # tried first, joint 7 aligned to the target
                seeds = [(0.0, self._align_q7(np.clip(q_start, self._lo, self._hi), rot)), *fixed]
            # With a start configuration, the roll nearest to the current pose first (short moves);
            # else the roll that some fixed seed matches best (fast convergence).
            key = seeds[0][0] if ref_rot is None else _rot_angle(ref_rot, rot)
            ranked.append((key, roll, r_lab, pos, rot, [q for _, q in seeds[: self.n_seeds]]))
        ranked.sort(key=lambda c: c[0])
        for _, roll, r_lab, pos, rot, seeds in ranked:
            q = self._solve_target(pos, rot, seeds)
            if q is None:
                continue
            chk = self.check(q, r_lab)
            if chk.valid:
                yield PoseSolution(
                    direction=d_vec,
                    roll_rad=float(roll),
                    q=q,
                    rotation=r_lab,
                    translation_mm=np.zeros(3),
                    position_error_mm=chk.position_error_mm,
                    orientation_error_deg=chk.orientation_error_deg,
                )

    # -- internals --------------------------------------------------------------------------
    def _candidates(self, d_vec: np.ndarray, rolls: np.ndarray) -> list[tuple]:
        """The rolls of a direction whose rigid parts clear the beam and the scene, each as
        ``(roll, R_lab, pos, rot, fixed seeds ranked)`` (:meth:`target`, :meth:`_ranked_seeds`).

        A pure function of the direction and the rolls, so it is kept per direction (at most
        ``_CANDIDATE_CACHE`` of them): the acquisition loop asks again and again for the same
        sphere pixels, and only the IK from the current configuration depends on where the arm is.
        """
        key = (d_vec.tobytes(), rolls.tobytes())
        hit = self._candidate_cache.get(key)
        if hit is not None:
            return hit
        out = []
        for roll in rolls:
            r_lab, pos, rot = self.target(d_vec, roll)
            if self.rigid_ok(pos, rot):
                seeds = self._ranked_seeds(pos, rot)
                for arr in (r_lab, pos, rot, *(q for _, q in seeds)):
                    arr.setflags(write=False)  # shared by every later call: never written in place
                out.append((float(roll), r_lab, pos, rot, seeds))
        self._candidate_cache.put(key, out)
        return out

    def _ranked_seeds(self, pos: np.ndarray, rot: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """The fixed seeds with joint 7 aligned to the target, sorted by their remaining distance
        to it (rotation angle in rad plus the position error over 0.2 m). Returns
        ``[(residual, q_aligned), ...]``.
        """
        out = []
        for q in self._seed_qs:
            qa = self._align_q7(np.clip(q, self._lo, self._hi), rot)
            self.scene.kinematics(self.data, qa)
            cur = self.data.site_xmat[self.scene.sample_site].reshape(3, 3)
            res = _rot_angle(cur, rot) + float(np.linalg.norm(self.data.site_xpos[self.scene.sample_site] - pos)) / 0.2
            out.append((res, qa))
        out.sort(key=lambda x: x[0])
        return out

    def _align_q7(self, q: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """``q`` with joint 7 turned to best match ``rot``'s turn about the holder axis."""
        d = self.data
        self.scene.kinematics(d, q)
        cur = d.site_xmat[self.scene.sample_site].reshape(3, 3)
        mm = rot.T @ cur
        phi = np.arctan2(mm[0, 1] - mm[1, 0], mm[0, 0] + mm[1, 1])
        q = q.copy()
        q7 = q[6] - phi
        lo, hi = self._lo[6], self._hi[6]
        cands = [q7 + 2 * np.pi * k for k in (-1, 0, 1)]
        inside = [c for c in cands if lo <= c <= hi]
        q[6] = min(inside, key=lambda c: abs(c - q[6])) if inside else np.clip(q7, lo, hi)
        return q

    def ik_from(self, seed, pos, rot, avoid_collisions: bool = False) -> np.ndarray | None:
        """One IK run from ``seed`` (joint 7 aligned first) to the world target ``pos`` (m), ``rot``.

        ``avoid_collisions`` adds mink's ``CollisionAvoidanceLimit``. Returns the converged
        configuration (not yet validated: see :meth:`check`) or ``None``.
        """
        rot = np.asarray(rot, dtype=float)
        pos = np.asarray(pos, dtype=float)
        self.frame_task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos))
        q0 = self._align_q7(np.clip(np.asarray(seed, dtype=float), self._lo, self._hi), rot)
        return self._run_ik(q0, self.limits_avoid if avoid_collisions else self.limits_plain)

    def _solve_target(self, pos: np.ndarray, rot: np.ndarray, seeds) -> np.ndarray | None:
        self.frame_task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos))
        for q0 in seeds:
            q = self._run_ik(q0, self.limits_plain)
            if q is None:
                continue
            self.scene.kinematics(self.data, q)
            if not self.scene.in_collision(self.data):
                return q
            q = self._run_ik(q0, self.limits_avoid)
            if q is not None:
                return q
        return None

    def _run_ik(self, q0: np.ndarray, limits) -> np.ndarray | None:
        conf = self.configuration
        conf.update(q0)
        self.posture_task.set_target(q0)
        self.stats["ik_runs"] += 1
        history = []
        for it in range(self.max_iters):
            err = self.frame_task.compute_error(conf)
            pe, oe = np.linalg.norm(err[:3]), np.linalg.norm(err[3:])
            if pe < self._POS_TOL_M and oe < self._ORI_TOL_RAD:
                self.stats["ik_iters"] += it
                return np.clip(conf.q.copy(), self._lo, self._hi)
            total = pe + 0.2 * oe
            history.append(total)
            if it >= self.STAG_START and total > self.STAG_RATIO * history[it - self.STAG_LAG]:
                break  # stagnating: a limit or a collision blocks this seed
            try:
                vel = mink.solve_ik(conf, self.tasks, 1.0, "daqp", damping=1e-4, limits=limits)
            except mink.NoSolutionFound:
                break
            conf.integrate_inplace(vel, 1.0)
        self.stats["ik_iters"] += it
        return None


_CANDIDATE_CACHE = 8192
"""Directions whose roll candidates a ``PoseSolver`` keeps (a few kB each; the paper's loop
sphere has 4,332 pixels)."""

_VMAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
"""Panda joint velocity limits, rad/s (``docs/robot.md``): the solution closest to ``q_start`` is the one
with the shortest slowest-joint travel time."""
