"""RobotCell: moves with hardware failures and pose errors, reproducible from the generator."""

from __future__ import annotations

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.errors import RobotError
from ctgym.geometry import rotation_angle_deg
from ctgym.robot import RobotCell


@pytest.fixture(scope="module")
def faulty_cell():
    return RobotCell(load_config("fast", {"robot.hardware_failure_prob": 0.4, "robot.exposure_s": 0.5}))


@pytest.fixture(scope="module")
def poses(faulty_cell):
    """A few reachable poses from home (solved once)."""
    out = []
    for d in ([1.0, 0.0, 0.2], [0.0, 1.0, -0.3], [-1.0, 0.3, 0.1], [0.3, -1.0, 0.4]):
        sol = faulty_cell.solve(d, q_start=faulty_cell.home_q)
        assert sol is not None
        out.append(sol)
    return out


def _episode(cell, poses, seed):
    rng = np.random.default_rng(seed)
    q = cell.home_q
    out = []
    for sol in poses * 3:
        res = cell.move(q, sol, rng)
        out.append((res.failed, res.duration_s, res.path[-1].copy()))
        q = res.path[-1]
    return out


def test_same_seed_same_failures_and_durations(faulty_cell, poses):
    a = _episode(faulty_cell, poses, 11)
    b = _episode(faulty_cell, poses, 11)
    assert [x[0] for x in a] == [x[0] for x in b]
    np.testing.assert_array_equal([x[1] for x in a], [x[1] for x in b])
    np.testing.assert_array_equal(np.array([x[2] for x in a]), np.array([x[2] for x in b]))
    c = _episode(faulty_cell, poses, 12)
    assert [x[0] for x in a] != [x[0] for x in c]


def test_failure_rate_and_failed_move_semantics(faulty_cell, poses):
    rng = np.random.default_rng(0)
    q0 = faulty_cell.home_q
    results = [faulty_cell.move(q0, poses[0], rng) for _ in range(150)]
    failed = [r for r in results if r.failed]
    assert 0.28 < len(failed) / len(results) < 0.52  # p = 0.4, 150 draws: > 3 sigma either side
    ok = [r for r in results if not r.failed]
    full = ok[0].motion_s
    for r in ok:
        assert r.duration_s == pytest.approx(full + 0.5)  # exposure added once the pose is reached
        np.testing.assert_allclose(r.path[-1], poses[0].q)
    for r in failed:
        assert 0 <= r.duration_s <= full  # stopped part way, no exposure
        assert r.path[-1].shape == (7,)
        assert faulty_cell.planner.valid(r.path[-1])  # stopped on the checked path


def test_real_pose_error_statistics_and_reproducibility(fast_config):
    cell = RobotCell(load_config("fast", {"robot.pose_error_deg": 0.2, "robot.pose_error_mm": 0.5}))
    sol = cell.solve([1.0, 0.0, 0.1])
    rng = np.random.default_rng(3)
    draws = [cell.real_pose(sol, rng) for _ in range(3000)]
    angles = np.array([rotation_angle_deg(sol.rotation, r) for r, _ in draws])
    shifts = np.array([t for _, t in draws])
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(0.2, rel=0.06)
    np.testing.assert_allclose(shifts.std(axis=0), 0.5, rtol=0.08)
    np.testing.assert_allclose(shifts.mean(axis=0), 0.0, atol=0.05)
    for r, _ in draws[:20]:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    again = cell.real_pose(sol, np.random.default_rng(3))
    np.testing.assert_array_equal(again[0], draws[0][0])
    np.testing.assert_array_equal(again[1], draws[0][1])
    exact = RobotCell(load_config("fast", {"robot.pose_error_deg": 0.0, "robot.pose_error_mm": 0.0}))
    r0, t0 = exact.real_pose(sol, rng)
    np.testing.assert_allclose(r0, sol.rotation, atol=1e-15)
    np.testing.assert_array_equal(t0, sol.translation_mm)


def test_move_falls_back_to_another_roll_when_the_asked_one_is_blocked(cell):
    """A pose whose configuration collides is unreachable itself; the move picks another roll."""
    d = np.array([1.0, 0.0, 0.2])
    good = cell.solve(d, q_start=cell.home_q)
    blocked = type(good)(
        good.direction,
        good.roll_rad,
        np.array([0.39, 1.74, 0.53, -1.81, -1.18, 2.37, 1.28]),
        good.rotation,
        good.translation_mm,
    )
    res = cell.move(cell.home_q, blocked, np.random.default_rng(0))
    assert res is not None and not res.failed
    assert res.solution.roll_rad != blocked.roll_rad
    assert cell.check(res.path[-1], res.solution.rotation).valid


def test_move_rejects_bad_start(cell):
    sol = cell.solve([1.0, 0.0, 0.2])
    with pytest.raises(RobotError, match="q_from"):
        cell.move(np.zeros(6), sol, np.random.default_rng(0))
