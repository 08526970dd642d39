"""Joint-space motion between acquisition poses: collision-checked paths and their durations.

Paths. The straight joint-space segment is tried first and checked for collisions (not for the
beam, which matters only at the acquisition pose) at a resolution derived from the kinematics:
a step ``dq`` moves no point of the arm or the sample by more than ``sum_i |dq_i| R_i``, where
``R_i`` bounds the distance of every collision geom downstream of joint ``i`` from that joint
(chain offsets plus geom bounding radii, :meth:`MotionPlanner.joint_reach_m`). Steps are chosen
so this bound stays below ``resolution_mm`` (default 10 mm, well under the thinnest collision
body: the 10 mm stem, the 50 mm table top). If the segment is blocked, OMPL's RRTConnect plans
with MuJoCo as the state-validity checker, bounded by a number of collision checks
(``MAX_PLAN_CHECKS``), not by seconds, and seeded from the caller's generator
(``ompl.util.RNG.setSeed``; same seed, same path, however loaded the machine), with OMPL's
discrete motion checking set to the same Cartesian bound (through ``||R||_2``); the simplified
path is re-verified segment by segment with the check above.

Timing. Each straight segment is time-parametrised by ruckig from rest to rest (the arm stops
at every waypoint) with phase synchronisation, which keeps the motion on the straight segment
that was checked. Limits per joint (``docs/robot.md``): Franka's velocity limits; accelerations either
MoveIt's conservative Panda values (``limits: moveit``, the default) or libfranka's hardware
limits (``limits: hardware``); jerk libfranka's in both cases (MoveIt's Panda config sets none).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np
import ruckig

from ctgym.errors import RobotError
from ctgym.robot.scene import Scene

__all__ = [
    "ACCELERATION_LIMITS",
    "JERK_LIMITS",
    "VELOCITY_LIMITS",
    "MotionPlanner",
    "MoveResult",
]

VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
"""rad/s, libfranka (MoveIt's Panda config uses the same)."""

ACCELERATION_LIMITS = {
    "hardware": np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    "moveit": np.array([3.75, 1.875, 2.5, 3.125, 3.75, 5.0, 5.0]),
}
"""rad/s^2: libfranka's rate limits, or MoveIt's panda_moveit_config joint_limits.yaml."""

JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
"""rad/s^3, libfranka (used with either acceleration set)."""

MAX_PLAN_CHECKS = 200_000
"""Collision checks one RRTConnect query may make (about 5 s of checking on one shared 2-core
CPU core; the longest query of two measured episodes made 33,470)."""


@dataclass(frozen=True, eq=False)
class MoveResult:
    """The outcome of one move to an acquisition pose.

    Attributes:
        duration_s: time the move took: the motion plus, when the pose was reached, the
            exposure of one image; on a hardware failure the motion up to the failure.
        path: ``(K, 7)`` joint waypoints, rad, from the start to where the arm ended (straight
            segments in joint space; ``path[-1]`` is the arm's configuration afterwards).
        failed: a hardware failure stopped the move; the pose counts as attempted and failed.
        solution: the pose moved to (another roll than asked if the asked one was blocked),
            a :class:`ctgym.robot.ik.PoseSolution`.
        motion_s: the motion alone, s.
        planner: ``"direct"`` (straight segment) or ``"rrtconnect"``.
    """

    duration_s: float
    path: np.ndarray
    failed: bool
    solution: object
    motion_s: float
    planner: str

    def __post_init__(self):
        path = np.array(self.path, dtype=np.float64)
        path.setflags(write=False)
        object.__setattr__(self, "path", path)


class MotionPlanner:
    """Collision-free joint paths and their durations in one :class:`Scene`.

    Args:
        scene: the compiled cell.
        limits: ``"moveit"`` or ``"hardware"`` accelerations.
        resolution_mm: largest Cartesian travel of any point between two collision checks.
        max_checks: budget of one OMPL query, in collision checks (not seconds: a time budget
            would make the path depend on the machine's load).
    """

    def __init__(
        self, scene: Scene, limits: str = "moveit", resolution_mm: float = 10.0, max_checks: int = MAX_PLAN_CHECKS
    ):
        if limits not in ACCELERATION_LIMITS:
            raise RobotError(f"limits must be one of {sorted(ACCELERATION_LIMITS)}, got {limits!r}")
        if resolution_mm <= 0 or int(max_checks) != max_checks or max_checks < 1:
            raise RobotError(
                f"resolution_mm must be > 0 and max_checks a positive integer, got {resolution_mm}, {max_checks}"
            )
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(scene.model)
        self.limits = limits
        self.max_velocity = VELOCITY_LIMITS
        self.max_acceleration = ACCELERATION_LIMITS[limits]
        self.max_jerk = JERK_LIMITS
        self.resolution_m = resolution_mm / 1000.0
        self.max_checks = int(max_checks)
        self.reach_m = self.joint_reach_m()
        self._otg = ruckig.Ruckig(7)
        self.stats = {"checks": 0, "ompl_queries": 0}

    # -- collision checking -----------------------------------------------------------------
    def joint_reach_m(self) -> np.ndarray:
        """``(7,)`` bound on the distance of any collision geom downstream of joint ``i`` from it, m."""
        m = self.model
        colliding = np.concatenate([self.scene.arm_geoms, self.scene.sample_geoms])
        extent = np.zeros(m.nbody)
        for g in colliding:
            b = m.geom_bodyid[g]
            extent[b] = max(extent[b], np.linalg.norm(m.geom_pos[g]) + m.geom_rbound[g])
        reach = np.zeros(7)
        for j in range(7):
            root = m.jnt_bodyid[j]
            best = 0.0
            for b in range(m.nbody):
                # chain length from the joint's body to b, if b is downstream
                length, node = 0.0, b
                while node != root and node != 0:
                    length += np.linalg.norm(m.body_pos[node])
                    node = m.body_parentid[node]
                if node == root:
                    best = max(best, length + extent[b])
            reach[j] = best
        return reach

    def valid(self, q) -> bool:
        """Collision-free (contacts with negative distance only) at ``q``."""
        self.stats["checks"] += 1
        self.scene.kinematics(self.data, q)
        return not self.scene.in_collision(self.data)

    def n_checks(self, q_a, q_b) -> int:
        """Checks needed on the segment so that no point travels more than the resolution between two."""
        travel = float(np.abs(np.asarray(q_b) - np.asarray(q_a)) @ self.reach_m)
        return max(1, int(np.ceil(travel / self.resolution_m)))

    def segment_clear(self, q_a, q_b) -> bool:
        """The straight segment from ``q_a`` (assumed valid) to ``q_b``, end included, is collision-free."""
        q_a = np.asarray(q_a, dtype=float)
        q_b = np.asarray(q_b, dtype=float)
        n = self.n_checks(q_a, q_b)
        # End first: a blocked goal is the common failure and costs one check.
        if not self.valid(q_b):
            return False
        # Then a coarse-to-fine (bisection) order finds a blocked middle early.
        for k in _bisection_order(n):
            if not self.valid(q_a + (q_b - q_a) * (k / n)):
                return False
        return True

    def path_clear(self, path) -> bool:
        return all(self.segment_clear(a, b) for a, b in itertools.pairwise(path))

    # -- planning ---------------------------------------------------------------------------
    def plan(self, q_from, q_to, seed: int) -> tuple[np.ndarray, str] | None:
        """``((K, 7) waypoints, planner name)`` from ``q_from`` to ``q_to``, or ``None`` if blocked."""
        q_from = np.asarray(q_from, dtype=float)
        q_to = np.asarray(q_to, dtype=float)
        if self.segment_clear(q_from, q_to):
            return np.stack([q_from, q_to]), "direct"
        if not self.valid(q_to):
            return None
        path = self._rrt_connect(q_from, q_to, seed)
        if path is None or not self.path_clear(path):
            return None
        return path, "rrtconnect"

    def _rrt_connect(self, q_from: np.ndarray, q_to: np.ndarray, seed: int) -> np.ndarray | None:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        self.stats["ompl_queries"] += 1
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(int(seed))
        lo, hi = self.scene.joint_limits[:, 0], self.scene.joint_limits[:, 1]
        space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        for i in range(7):
            bounds.setLow(i, float(lo[i]))
            bounds.setHigh(i, float(hi[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)

        def is_valid(state) -> bool:
            return self.valid([state[i] for i in range(7)])

        setup.setStateValidityChecker(is_valid)
        info = setup.getSpaceInformation()
        # OMPL steps in L2 joint distance; sum_i |dq_i| R_i <= ||dq||_2 ||R||_2 keeps the bound.
        step = self.resolution_m / float(np.linalg.norm(self.reach_m))
        info.setStateValidityCheckingResolution(step / space.getMaximumExtent())
        start, goal = space.allocState(), space.allocState()
        for i in range(7):
            start[i] = float(q_from[i])
            goal[i] = float(q_to[i])
        setup.setStartAndGoalStates(start, goal)
        setup.setPlanner(og.RRTConnect(info))
        # The planner stops after a fixed number of collision checks, so a query gives the same
        # path on a loaded machine as on a quiet one.
        budget = self.stats["checks"] + self.max_checks
        solved = setup.solve(ob.PlannerTerminationCondition(lambda: self.stats["checks"] >= budget))
        if not solved or not setup.haveExactSolutionPath():
            return None
        # Shorten with a fixed amount of work, not SimpleSetup.simplifySolution(time), whose
        # result depends on the machine's speed (docs/robot.md).
        path = setup.getSolutionPath()
        simplifier = og.PathSimplifier(info)
        simplifier.reduceVertices(path)
        simplifier.collapseCloseVertices(path)
        return np.array([[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())])  # (K, 7)

    # -- timing -----------------------------------------------------------------------------
    def segment_trajectory(self, q_a, q_b) -> ruckig.Trajectory:
        """The rest-to-rest, phase-synchronised ruckig trajectory along one straight segment."""
        inp = ruckig.InputParameter(7)
        inp.current_position = list(map(float, q_a))
        inp.target_position = list(map(float, q_b))
        inp.current_velocity = [0.0] * 7
        inp.target_velocity = [0.0] * 7
        inp.max_velocity = self.max_velocity.tolist()
        inp.max_acceleration = self.max_acceleration.tolist()
        inp.max_jerk = self.max_jerk.tolist()
        inp.synchronization = ruckig.Synchronization.Phase
        traj = ruckig.Trajectory(7)
        result = self._otg.calculate(inp, traj)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RobotError(f"ruckig could not time the segment {list(q_a)} -> {list(q_b)}: {result}")
        return traj

    def segment_duration(self, q_a, q_b) -> float:
        """Seconds of the straight move from ``q_a`` to ``q_b``, rest to rest (collisions not checked)."""
        return float(self.segment_trajectory(q_a, q_b).duration)

    def duration(self, path) -> float:
        """Seconds to follow ``path`` ``(K, 7)``, stopping at every waypoint."""
        return float(sum(self.segment_trajectory(a, b).duration for a, b in itertools.pairwise(path)))

    def stop_at(self, path, t_s: float) -> np.ndarray:
        """``(K', 7)``: the part of ``path`` travelled in the first ``t_s`` seconds (ends where the arm is)."""
        out = [np.asarray(path[0], dtype=float)]
        t_left = float(t_s)
        for a, b in itertools.pairwise(path):
            traj = self.segment_trajectory(a, b)
            if t_left >= traj.duration:
                out.append(np.asarray(b, dtype=float))
                t_left -= traj.duration
                continue
            pos, _, _ = traj.at_time(max(t_left, 0.0))
            out.append(np.asarray(pos, dtype=float))
            break
        return np.stack(out)


def _bisection_order(n: int) -> list[int]:
    """Indices 1 .. n-1 in coarse-to-fine order (midpoint first, then quarter points, ...)."""
    order: list[int] = []
    seen = {0, n}
    step = n
    while step > 1:
        half = step / 2
        k = half
        while k < n:
            i = round(k)
            if i not in seen:
                seen.add(i)
                order.append(i)
            k += step
        step = half
    order.extend(i for i in range(1, n) if i not in seen)
    return order
