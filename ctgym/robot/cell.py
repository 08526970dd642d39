"""``RobotCell``: the arm, the scanner and the sample holder as one object the loop drives.

It owns one :class:`~ctgym.robot.scene.Scene` (the MuJoCo model), one
:class:`~ctgym.robot.ik.PoseSolver` and one :class:`~ctgym.robot.motion.MotionPlanner`, and
adds the two random effects of real hardware, drawn only from the generator passed in:
hardware failures during a move and the error between the commanded and the reached pose.
"""

from __future__ import annotations

import importlib.metadata

import mujoco
import numpy as np

from ctgym.config import Config, config_hash, load_config
from ctgym.errors import RobotError
from ctgym.geometry import rotation_matrix
from ctgym.robot.ik import ORIENTATION_TOL_DEG, POSITION_TOL_MM, PoseCheck, PoseSolution, PoseSolver
from ctgym.robot.motion import MotionPlanner, MoveResult
from ctgym.robot.scene import HOME_Q, Scene, build_scene, panda_asset_dir
from ctgym.robot.seeds import SEED_CONFIGURATIONS

__all__ = ["RobotCell"]

_CELL_VERSION = 1  # bump when solver or scene logic changes what a cached map would contain


class RobotCell:
    """The robotic sample holder in its CT cell.

    Args:
        config: a :class:`ctgym.config.Config`, a built-in config name or a YAML path.
        sample_radius_mm: radius of the sample's collision sphere about the sample origin.

    Attributes:
        scene, solver, planner: the model, the pose solver and the motion planner.
        home_q: ``(7,)`` Franka's ready configuration, where an episode starts.
    """

    def __init__(self, config: Config | str | None = None, sample_radius_mm: float = 50.0):
        self.config = config if isinstance(config, Config) else load_config(config)
        rc = self.config.robot
        self.scene: Scene = build_scene(self.config, sample_radius_mm)
        self.solver = PoseSolver(self.scene, n_rolls=rc.n_rolls, n_seeds=rc.n_seeds)
        self.planner = MotionPlanner(self.scene, limits=rc.limits)
        self._data = mujoco.MjData(self.scene.model)

    @property
    def home_q(self) -> np.ndarray:
        return HOME_Q.copy()

    def cache_key(self) -> str:
        """Hash of everything a pose search depends on: the model XML (asset paths left out), the
        solver settings and fixed IK seeds, the versions of the Panda assets and of the libraries,
        this code's version.
        """
        s = self.solver
        xml = self.scene.xml.replace(str(panda_asset_dir()), "<panda_assets>")
        versions = {pkg: importlib.metadata.version(pkg) for pkg in ("gymnasium-robotics", "mujoco", "mink")}
        return config_hash(
            xml,
            versions,
            {"n_rolls": s.n_rolls, "n_seeds": s.n_seeds, "max_iters": s.max_iters, "seeds": SEED_CONFIGURATIONS},
            {"pos_tol_mm": POSITION_TOL_MM, "ori_tol_deg": ORIENTATION_TOL_DEG, "version": _CELL_VERSION},
        )

    # -- poses ------------------------------------------------------------------------------
    def solve(self, direction, q_start=None, *, max_solutions: int | None = None, rolls=None) -> PoseSolution | None:
        """A valid pose for the viewing ``direction`` (sample frame), or ``None`` if unreachable.

        With ``q_start`` (the current configuration) the closer (in slowest-joint travel time) of
        the first two valid rolls is kept; without, the first valid roll. ``max_solutions``
        overrides how many valid rolls are compared; ``rolls`` (rad) replaces the evenly spaced
        ``config.robot.n_rolls`` rolls.
        """
        if max_solutions is None:
            max_solutions = 1 if q_start is None else 2
        if q_start is not None:
            q_start = self._as_q(q_start, "q_start")
        return self.solver.solve(direction, q_start, max_solutions=max_solutions, rolls=rolls)

    def check(self, q, rotation, translation_mm=(0.0, 0.0, 0.0)) -> PoseCheck:
        """Why ``q`` is or is not a valid acquisition pose for a commanded lab pose."""
        return self.solver.check(self._as_q(q, "q"), rotation, translation_mm)

    def sample_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: the sample pose ``(R (3, 3) sample->lab, t (3,) mm)`` at ``q``."""
        self.scene.kinematics(self._data, self._as_q(q, "q"))
        return self.scene.sample_pose_lab(self._data)

    def real_pose(self, solution: PoseSolution, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The pose the arm really reaches: the command perturbed by the configured pose error.

        The rotation error turns about a uniformly random axis by an angle drawn from a normal
        distribution of std ``pose_error_deg``; the translation error is normal with std
        ``pose_error_mm`` per axis. Draws 4 + 3 numbers from ``rng`` (axis, angle, translation).

        Returns:
            ``(R (3, 3) sample->lab, t (3,) mm)``.
        """
        rc = self.config.robot
        axis = rng.normal(size=3)
        angle = rng.normal() * np.deg2rad(rc.pose_error_deg)
        dt = rng.normal(size=3) * rc.pose_error_mm
        norm = np.linalg.norm(axis)
        r_err = rotation_matrix(axis / norm, angle) if norm > 0 else np.eye(3)
        return r_err @ np.asarray(solution.rotation), np.asarray(solution.translation_mm) + dt

    # -- motion -----------------------------------------------------------------------------
    def move(
        self, q_from, solution: PoseSolution, rng: np.random.Generator, planner_seed: int | None = None
    ) -> MoveResult | None:
        """Move from ``q_from`` to ``solution``; ``None`` if no collision-free path reaches any roll.

        Tries the straight joint path, then RRTConnect, then the direction's other valid rolls
        (each straight, then RRTConnect). A hardware failure (probability
        ``hardware_failure_prob``) stops the arm at a uniformly random time of the motion.
        Always draws three numbers from ``rng`` first (failure, failure time, planner seed;
        :meth:`skip_move_draws`), so the generator advances the same way whatever happens;
        ``planner_seed`` replaces the drawn planner seed (it is drawn all the same).
        """
        q_from = self._as_q(q_from, "q_from")
        rc = self.config.robot
        fail_draw, fail_time, seed = self._move_draws(rng)
        seed = seed if planner_seed is None else int(planner_seed) % (2**31 - 1)
        planned = self.planner.plan(q_from, solution.q, seed)
        target = solution
        if planned is None:
            for alt in self.solver.solutions(solution.direction, q_from, exclude_rolls=(solution.roll_rad,)):
                planned = self.planner.plan(q_from, alt.q, seed)
                if planned is not None:
                    target = alt
                    break
        if planned is None:
            return None
        path, how = planned
        motion_s = self.planner.duration(path)
        if fail_draw < rc.hardware_failure_prob:
            t_fail = fail_time * motion_s
            return MoveResult(t_fail, self.planner.stop_at(path, t_fail), True, target, t_fail, how)
        return MoveResult(motion_s + rc.exposure_s, path, False, target, motion_s, how)

    @staticmethod
    def _move_draws(rng: np.random.Generator) -> tuple[float, float, int]:
        return rng.random(), rng.random(), int(rng.integers(0, 2**31 - 1))

    def skip_move_draws(self, rng: np.random.Generator, n_moves: int) -> None:
        """Advance ``rng`` as ``n_moves`` calls of :meth:`move` do (a replayed scan's moves)."""
        for _ in range(int(n_moves)):
            self._move_draws(rng)

    # -- rendering --------------------------------------------------------------------------
    def render(self, q=None, width: int = 480, height: int = 360) -> np.ndarray:
        """An RGB view ``(height, width, 3)`` uint8 of the cell at ``q`` (default home).

        Raises ``RobotError`` when no OpenGL backend is available (set ``MUJOCO_GL``).
        """
        self.scene.kinematics(self._data, self.home_q if q is None else self._as_q(q, "q"))
        return self.scene.render(self._data, width=width, height=height)

    @staticmethod
    def _as_q(q, name: str) -> np.ndarray:
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (7,) or not np.all(np.isfinite(arr)):
            raise RobotError(f"{name} must be 7 finite joint angles (rad), got shape {arr.shape}: {q!r}")
        return arr
