"""``RobotCell``: the arm, the scanner and the sample holder as one object the loop drives.

It owns one :class:`~ctgym.robot.scene.Scene` (the MuJoCo model), one
:class:`~ctgym.robot.ik.PoseSolver` and one :class:`~ctgym.robot.motion.MotionPlanner`, and
adds the two random effects of real hardware, drawn only from the generator passed in:
hardware failures during a move and the error between the commanded and the reached pose.
With ``robot.pose_table`` (the default) an episode's poses and the moves between them come from
the cell's pose table and its kept plans (:mod:`ctgym.robot.table`): :meth:`RobotCell.pose` and
:meth:`RobotCell.move` are the one way every episode moves the arm.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import mujoco
import numpy as np

from ctgym.config import Config, config_hash, load_config
from ctgym.errors import RobotError
from ctgym.geometry import rotation_matrix
from ctgym.robot.ik import ORIENTATION_TOL_DEG, POSITION_TOL_MM, PoseCheck, PoseSolution, PoseSolver
from ctgym.robot.motion import MotionPlanner, MoveResult
from ctgym.robot.scene import HOME_Q, Scene, build_scene, panda_asset_dir
from ctgym.robot.seeds import SEED_CONFIGURATIONS
from ctgym.robot.table import (
    BLOCKED,
    ROBOT_FOLDER,
    PlanCache,
    PlannedMove,
    PoseTable,
    load_pose_table,
    pair_seed,
)

__all__ = ["RobotCell"]

_CELL_VERSION = 1  # bump when solver or scene logic changes what a cached map would contain


class RobotCell:
    """The robotic sample holder in its CT cell.

    Args:
        config: a :class:`ctgym.config.Config`, a built-in config name or a YAML path.
        sample_radius_mm: radius of the sample's collision sphere about the sample origin.
        data_folder: a measurement data set's config folder (``MeasurementStore.folder``): the
            pose table and the plans of its moves are kept there; ``None``: the table in the
            cache, the plans in memory.

    Attributes:
        scene, solver, planner: the model, the pose solver and the motion planner.
        home_q: ``(7,)`` Franka's ready configuration, where an episode starts.
    """

    def __init__(
        self,
        config: Config | str | None = None,
        sample_radius_mm: float = 50.0,
        *,
        data_folder: str | Path | None = None,
    ):
        self.config = config if isinstance(config, Config) else load_config(config)
        rc = self.config.robot
        self.scene: Scene = build_scene(self.config, sample_radius_mm)
        self.solver = PoseSolver(self.scene, n_rolls=rc.n_rolls, n_seeds=rc.n_seeds)
        self.planner = MotionPlanner(self.scene, limits=rc.limits)
        self._data = mujoco.MjData(self.scene.model)
        self.data_folder = Path(data_folder) if data_folder is not None else None
        self._table: PoseTable | None = None
        self._plans: PlanCache | None = None
        self.table_seconds = 0.0  # what reading or building the pose table took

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

    # -- the pose table ---------------------------------------------------------------------
    def pose_table(self) -> PoseTable:
        """This cell's table for the config's scout and loop spheres, read or built on first use
        (whatever ``robot.pose_table`` says; :mod:`ctgym.robot.table`)."""
        if self._table is None:
            sph = self.config.sphere
            self._table, self.table_seconds = load_pose_table(
                self, sph.scout_nside, sph.loop_nside, data_folder=self.data_folder
            )
            plans = self.data_folder / ROBOT_FOLDER / "plans" if self.data_folder is not None else None
            self._plans = PlanCache(self._table.key, plans)
        return self._table

    @property
    def table(self) -> PoseTable | None:
        """The pose table episodes use, or ``None`` with ``robot.pose_table: false``."""
        return self.pose_table() if self.config.robot.pose_table else None

    @property
    def plans(self) -> PlanCache | None:
        """The kept plans of the table's moves (``None`` before the table is loaded)."""
        return self._plans

    def pose(self, direction, q_from) -> PoseSolution | None:
        """The pose an episode moves to for ``direction`` from the configuration ``q_from``.

        With the pose table: among the direction's valid table rolls the one with the shortest
        straight move from ``q_from`` in time (``PoseTable.rolls_by_time``; ``None`` if the table
        has none); a direction the table does not hold, and every direction with
        ``robot.pose_table: false``, is solved live (:meth:`solve` from ``q_from``).
        """
        q_from = self._as_q(q_from, "q_from")
        table = self.table
        d = table.direction_index(direction) if table is not None else None
        if d is None:
            return self.solve(direction, q_start=q_from)
        rolls = table.rolls_by_time(d, q_from, self.planner)
        return table.solution(d, rolls[0]) if rolls else None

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

        To a pose table entry (with ``robot.pose_table``) the other rolls are the table's, the
        planner seed is :func:`ctgym.robot.table.pair_seed` of the two configurations (neither
        drawn nor ``planner_seed``), and from a table configuration or home the plan is kept and
        served on the pair's next use.
        """
        q_from = self._as_q(q_from, "q_from")
        rc = self.config.robot
        fail_draw, fail_time, seed = self._move_draws(rng)
        table = self._table if rc.pose_table else None  # a table entry comes from a loaded table
        entry = table.entry_of(solution.q) if table is not None else None
        if entry is not None:
            planned = self._table_move(q_from, *entry)
            if planned is None:
                return None
            target = table.solution(entry[0], planned.roll)
            path, how, motion_s = planned.path, planned.planner, planned.motion_s
        else:
            seed = seed if planner_seed is None else int(planner_seed) % (2**31 - 1)
            live = self._live_move(q_from, solution, seed)
            if live is None:
                return None
            path, how, target = live
            motion_s = self.planner.duration(path)
        if fail_draw < rc.hardware_failure_prob:
            t_fail = fail_time * motion_s
            return MoveResult(t_fail, self.planner.stop_at(path, t_fail), True, target, t_fail, how)
        return MoveResult(motion_s + rc.exposure_s, path, False, target, motion_s, how)

    def _live_move(self, q_from: np.ndarray, solution: PoseSolution, seed: int):
        """``(path, planner, target)`` to ``solution`` or, blocked, to another roll solved live; or ``None``."""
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
        return planned[0], planned[1], target

    def _table_move(self, q_from: np.ndarray, d: int, r: int) -> PlannedMove | None:
        """The plan from ``q_from`` to table entry ``(d, r)`` or, if blocked, to the row's other
        valid rolls, quickest first; kept when ``q_from`` is a table configuration or home."""
        table, plans = self._table, self._plans
        q_to = table.q[d, r]
        keep = table.entry_of(q_from) is not None or np.array_equal(q_from, HOME_Q)
        hit = plans.get(q_from, q_to) if keep else None
        if hit is not None:
            return None if hit == BLOCKED else hit
        seed = pair_seed(q_from, q_to)
        planned = None
        for roll in [r, *(k for k in table.rolls_by_time(d, q_from, self.planner) if k != r)]:
            found = self.planner.plan(q_from, table.q[d, roll], seed)
            if found is not None:
                path = found[0].copy()
                path[-1] = table.q[d, roll]  # the arm stops exactly at the entry, so the next move is kept too
                planned = PlannedMove(roll, path, found[1], self.planner.duration(path))
                break
        if keep:
            plans.put(q_from, q_to, BLOCKED if planned is None else planned)
        return planned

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
