"""Motion: collision-checked paths, their resolution bound, and ruckig durations under the limits."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from ctgym.errors import RobotError
from ctgym.robot.motion import ACCELERATION_LIMITS, JERK_LIMITS, VELOCITY_LIMITS, MotionPlanner
from ctgym.robot.scene import HOME_Q, JOINT_LIMITS

# A straight joint path between two valid configurations that sweeps link 5 through the tube
# head (found in a seeded episode; the collision is about a quarter of the way along).
BLOCKED_FROM = np.array([2.047, -1.762, -1.927, -2.103, 1.444, 1.015, -0.051])
BLOCKED_TO = np.array([-0.144, -0.16, 0.112, -1.691, 0.047, 1.531, 1.082])


def _collision_points(scene, data) -> np.ndarray:
    """World points on every collision geom: hull vertices of meshes, 14 surface points of spheres/capsules."""
    m = scene.model
    pts = []
    dirs = np.vstack(
        [np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / 3**0.5]
    )
    for g in np.concatenate([scene.arm_geoms, scene.sample_geoms]):
        rot = data.geom_xmat[g].reshape(3, 3)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = m.geom_dataid[g]
            local = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
        else:
            local = dirs * m.geom_size[g][0]
        pts.append(data.geom_xpos[g] + local @ rot.T)
    return np.vstack(pts)


def test_joint_reach_bounds_the_travel_of_every_point(cell):
    planner = cell.planner
    scene = cell.scene
    d0, d1 = mujoco.MjData(scene.model), mujoco.MjData(scene.model)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(30):
        q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        dq = rng.normal(size=7) * 0.02
        scene.kinematics(d0, q)
        scene.kinematics(d1, q + dq)
        travel = np.linalg.norm(_collision_points(scene, d1) - _collision_points(scene, d0), axis=1).max()
        bound = np.abs(dq) @ planner.reach_m
        assert travel <= bound
        worst = max(worst, travel / bound)
    assert worst > 0.3  # the bound is not uselessly loose
    assert planner.n_checks(HOME_Q, HOME_Q + 0.5) * planner.resolution_m >= 0.5 * planner.reach_m.sum()


def test_blocked_straight_path_is_caught_and_replanned(cell):
    planner = cell.planner
    assert planner.valid(BLOCKED_FROM) and planner.valid(BLOCKED_TO)
    assert not planner.segment_clear(BLOCKED_FROM, BLOCKED_TO)
    planned = planner.plan(BLOCKED_FROM, BLOCKED_TO, seed=7)
    assert planned is not None
    path, how = planned
    assert how == "rrtconnect" and len(path) >= 3
    np.testing.assert_array_equal(path[0], BLOCKED_FROM)
    np.testing.assert_allclose(path[-1], BLOCKED_TO, atol=1e-12)
    # Independent check at 2 mm: no configuration along the path collides.
    fine = MotionPlanner(cell.scene, resolution_mm=2.0)
    for a, b in itertools.pairwise(path):
        n = fine.n_checks(a, b)
        assert all(fine.valid(a + (b - a) * k / n) for k in range(n + 1))
    again, _ = planner.plan(BLOCKED_FROM, BLOCKED_TO, seed=7)
    np.testing.assert_array_equal(again, path)  # same seed, same path


def test_free_straight_path_is_direct(cell):
    sol = cell.solve([1.0, 0.0, 0.2], q_start=HOME_Q)
    path, how = cell.planner.plan(HOME_Q, sol.q, seed=0)
    assert how == "direct" and path.shape == (2, 7)


def _min_time_one_joint(delta, v, a):
    """Rest-to-rest minimum time of one joint with infinite jerk (bang-bang or trapezoid)."""
    if delta < v * v / a:
        return 2 * np.sqrt(delta / a)
    return delta / v + v / a


@pytest.mark.parametrize("limits", ["moveit", "hardware"])
def test_single_joint_duration_matches_the_analytic_minimum(cell, limits):
    planner = MotionPlanner(cell.scene, limits=limits)
    for joint in (0, 1, 5):
        for delta in (0.05, 0.5, 2.0):
            q_b = HOME_Q.copy()
            q_b[joint] += delta if HOME_Q[joint] + delta <= JOINT_LIMITS[joint, 1] else -delta
            t = planner.duration(np.stack([HOME_Q, q_b]))
            t_min = _min_time_one_joint(delta, VELOCITY_LIMITS[joint], ACCELERATION_LIMITS[limits][joint])
            jerk_slack = 2 * ACCELERATION_LIMITS[limits][joint] / JERK_LIMITS[joint]
            assert t_min - 1e-9 <= t <= t_min + jerk_slack + 1e-6


def test_duration_grows_with_joint_distance_and_respects_the_limits(cell):
    planner = cell.planner
    direction = np.array([0.8, -0.5, 0.4, 0.6, -1.0, 0.7, 1.2])
    durations = [planner.duration(np.stack([HOME_Q, HOME_Q + s * direction])) for s in (0.1, 0.3, 0.6, 1.0)]
    assert np.all(np.diff(durations) > 0)
    traj = planner.segment_trajectory(HOME_Q, HOME_Q + direction)
    ts = np.linspace(0, traj.duration, 400)
    samples = [traj.at_time(t) for t in ts]
    pos = np.array([s[0] for s in samples])
    vel = np.array([s[1] for s in samples])
    acc = np.array([s[2] for s in samples])
    assert np.all(np.abs(vel) <= VELOCITY_LIMITS * (1 + 1e-9))
    assert np.all(np.abs(acc) <= ACCELERATION_LIMITS["moveit"] * (1 + 1e-9))
    # Phase synchronisation: the arm stays on the straight segment that was checked.
    along = (pos - HOME_Q) @ direction / (direction @ direction)
    np.testing.assert_allclose(pos, HOME_Q + along[:, None] * direction, atol=1e-9)
    np.testing.assert_allclose(pos[-1], HOME_Q + direction, atol=1e-9)
    fast = MotionPlanner(cell.scene, limits="hardware")
    assert fast.duration(np.stack([HOME_Q, HOME_Q + direction])) < durations[-1]


def test_stop_at_cuts_the_path_where_the_arm_is(cell):
    planner = cell.planner
    path = np.stack([HOME_Q, HOME_Q + 0.3, HOME_Q + np.array([0.3, 0.1, 0.3, 0.3, 0.3, 0.3, 0.5])])
    total = planner.duration(path)
    np.testing.assert_array_equal(planner.stop_at(path, total + 1)[-1], path[-1])
    first = planner.duration(path[:2])
    cut = planner.stop_at(path, first + 1e-9)
    np.testing.assert_allclose(cut[-1], path[1], atol=1e-6)
    half = planner.stop_at(path, first / 2)
    assert len(half) == 2
    np.testing.assert_allclose(half[-1], HOME_Q + 0.15, atol=1e-9)  # symmetric profile: halfway at half time


def test_bad_limits_name_raises(cell):
    with pytest.raises(RobotError, match="limits"):
        MotionPlanner(cell.scene, limits="fast")


def test_a_query_is_bounded_by_collision_checks_not_seconds(cell, monkeypatch):
    """A slow machine gets the same path: collision checks 1 ms slower each (this query's 4,315
    then take over 4 s, past the 2 s the planner had when it was timed) change nothing; a budget
    too small for the query fails it, on any machine."""
    import time

    planner = MotionPlanner(cell.scene)
    path, _ = planner.plan(BLOCKED_FROM, BLOCKED_TO, seed=7)
    used = planner.stats["checks"]
    assert used > 2500  # enough checks that slowing each by 1 ms costs seconds

    slow = MotionPlanner(cell.scene)
    fast_valid = slow.valid
    monkeypatch.setattr(slow, "valid", lambda q: time.sleep(0.001) or fast_valid(q))
    t0 = time.perf_counter()
    slowed, _ = slow.plan(BLOCKED_FROM, BLOCKED_TO, seed=7)
    assert time.perf_counter() - t0 > 2.0
    np.testing.assert_array_equal(slowed, path)

    short = MotionPlanner(cell.scene, max_checks=50)
    assert short.plan(BLOCKED_FROM, BLOCKED_TO, seed=7) is None
    with pytest.raises(RobotError, match="max_checks a positive integer"):
        MotionPlanner(cell.scene, max_checks=0)
