"""Pose solving: valid poses are what they claim, invalid ones are refused."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest

from ctgym.errors import RobotError
from ctgym.geometry import direction_from_rotation, rotation_angle_deg, rotation_from_direction
from ctgym.robot.ik import SEED_CONFIGURATIONS
from ctgym.robot.scene import LAB_TO_WORLD

# Directions of an Nside 2 sphere whose holder axis is clear of the beam for some roll.
DIRECTIONS = [np.array(hp.pix2vec(2, p)) for p in (16, 19, 22, 25, 28, 31)]


@pytest.mark.parametrize("direction", DIRECTIONS, ids=lambda d: np.array2string(d, precision=2))
def test_valid_pose_puts_sample_at_isocentre_with_commanded_direction_and_roll(cell, dh, fast_config, direction):
    sol = cell.solve(direction)
    assert sol is not None
    # Independent forward kinematics (Franka's DH table + the frame rules of the cell).
    r_lab, t_mm = dh.sample_pose_lab(sol.q, fast_config)
    assert np.linalg.norm(t_mm) <= 0.1
    commanded = rotation_from_direction(direction, sol.roll_rad)
    assert rotation_angle_deg(r_lab, commanded) <= 0.05
    np.testing.assert_allclose(sol.rotation, commanded, atol=1e-12)
    assert np.degrees(np.arccos(np.clip(direction_from_rotation(r_lab) @ direction, -1, 1))) <= 0.05
    lo, hi = cell.scene.joint_limits.T
    assert np.all(sol.q >= lo) and np.all(sol.q <= hi)
    chk = cell.check(sol.q, sol.rotation)
    assert chk.valid and chk.contacts == () and chk.beam_intruders == ()
    assert sol.position_error_mm <= 0.1 and sol.orientation_error_deg <= 0.05


def test_rolls_are_evenly_spaced_and_the_solution_uses_one(cell, fast_config):
    rolls = cell.solver.rolls()
    assert len(rolls) == fast_config.robot.n_rolls
    np.testing.assert_allclose(np.diff(rolls), 2 * np.pi / len(rolls))
    sol = cell.solve(DIRECTIONS[0])
    assert np.min(np.abs(rolls - sol.roll_rad)) < 1e-12


@pytest.mark.parametrize("direction", [(0, 0, 1), (0, 0, -1), (0.1, 0, -0.99)])
def test_holder_axis_along_the_beam_is_unreachable(cell, direction):
    # The stem runs along the sample's z axis: looking along it puts the hand in the beam.
    assert cell.solve(direction) is None


def test_holder_axis_pointing_away_from_the_robot_is_unreachable(cell):
    """The arm would have to reach around the sample; the hand itself would clear the beam."""
    d = np.array([1.0, 0.0, 0.0])
    rolls = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    away = np.array([1.0, 0.0, 0.0])  # world +x: beyond the isocentre, seen from the robot base
    axes = [-(LAB_TO_WORLD @ rotation_from_direction(d, r))[:, 2] for r in rolls]
    roll = rolls[int(np.argmax([a @ away for a in axes]))]
    _, pos, rot = cell.solver.target(d, roll)
    assert cell.solver.rigid_ok(pos, rot)  # not refused by the hand-in-beam pre-check ...
    assert cell.solve(d, rolls=[roll]) is None  # ... but by the arm
    assert cell.solve(d) is not None  # other rolls do reach this direction


def test_planted_collision_and_beam_configurations_are_invalid(cell, planted):
    r = rotation_from_direction([1, 0, 0], 0.0)
    for name in ("table", "detector", "source", "self"):
        chk = cell.check(planted[name], r)
        assert chk.contacts and not chk.valid, name
    chk = cell.check(planted["beam"], r)
    assert chk.contacts == () and "link6_col" in chk.beam_intruders and not chk.valid


def test_check_measures_pose_errors(cell):
    sol = cell.solve(DIRECTIONS[1])
    assert cell.check(sol.q, sol.rotation).valid
    # Commanding a pose 0.2 mm off or 0.1 deg off makes the same q invalid.
    assert not cell.check(sol.q, sol.rotation, translation_mm=(0.2, 0.0, 0.0)).valid
    tilt = rotation_from_direction(sol.direction, sol.roll_rad + np.deg2rad(0.1))
    assert not cell.check(sol.q, tilt).valid
    out = sol.q.copy()
    out[3] = -0.01  # beyond joint 4's upper limit (-0.0698)
    assert not cell.check(out, sol.rotation).within_limits


def test_warm_start_reproduces_the_solution_and_solving_is_deterministic(cell):
    a = cell.solve(DIRECTIONS[2])
    b = cell.solve(DIRECTIONS[2])
    np.testing.assert_array_equal(a.q, b.q)
    warm = cell.solve(DIRECTIONS[2], q_start=a.q)
    assert warm.roll_rad == a.roll_rad
    np.testing.assert_allclose(warm.q, a.q, atol=1e-4)


def test_solution_with_q_start_is_not_farther_than_without(cell):
    rng = np.random.default_rng(5)
    q = cell.home_q
    for _ in range(5):
        d = rng.normal(size=3)
        d[2] *= 0.3  # stay in the reachable band
        near = cell.solve(d, q_start=q)
        if near is None:
            continue
        some = cell.solve(d, q_start=q, max_solutions=1)
        vmax = np.array([2.175] * 4 + [2.61] * 3)
        assert np.max(np.abs(near.q - q) / vmax) <= np.max(np.abs(some.q - q) / vmax) + 1e-9
        q = near.q


def test_fixed_seeds_are_what_they_document(cell):
    scene = cell.scene
    for name, (axis, q) in SEED_CONFIGURATIONS.items():
        r_lab, t_mm = cell.sample_pose(q)
        assert np.linalg.norm(t_mm) < 1.0, name
        holder_world = -(LAB_TO_WORLD @ r_lab)[:, 2]
        axis = np.asarray(axis) / np.linalg.norm(axis)
        assert np.degrees(np.arccos(np.clip(holder_world @ axis, -1, 1))) < 0.5, name
        data = cell.planner.data
        scene.kinematics(data, q)
        assert not scene.in_collision(data), name


def test_bad_direction_raises(cell):
    with pytest.raises(RobotError, match="direction"):
        cell.solve([0, 0, 0])
    with pytest.raises(RobotError, match="q_start"):
        cell.solve([1, 0, 0], q_start=[0, 0, 0])


def test_collision_avoidance_limit_steers_the_ik_clear(cell):
    """From the "side_below" seed, plain IK to this target ends with link 5 28 mm inside the
    tube head; with mink's CollisionAvoidanceLimit the same run converges collision-free.

    The pair is the one with the deepest contact among the runs that end like this when every
    Nside 4 pixel (RING), roll and fixed seed of the default cell is tried
    (:func:`_avoidance_cases`; ``test_avoidance_case_is_the_deepest_of_the_search`` reruns it).
    """
    solver = cell.solver
    d = np.array(hp.pix2vec(4, 14, nest=False))
    _, pos, rot = solver.target(d, 0.0)
    seed = SEED_CONFIGURATIONS["side_below"][1]
    plain = solver.ik_from(seed, pos, rot)
    assert plain is not None
    data = cell.planner.data
    cell.scene.kinematics(data, plain)
    assert cell.scene.in_collision(data)
    avoided = solver.ik_from(seed, pos, rot, avoid_collisions=True)
    assert avoided is not None
    cell.scene.kinematics(data, avoided)
    assert not cell.scene.in_collision(data)
    r_lab = rotation_from_direction(d, 0.0)
    chk = cell.check(avoided, r_lab)
    assert chk.position_error_mm <= 0.1 and chk.orientation_error_deg <= 0.05


def _avoidance_cases(cell, nside: int = 4):
    """``(depth m, pixel, roll index, seed name)`` of every run where plain IK converges into a
    penetrating contact and IK with CollisionAvoidanceLimit converges clear within the tolerances."""
    solver = cell.solver
    data = cell.planner.data
    for pix in range(hp.nside2npix(nside)):
        d = np.array(hp.pix2vec(nside, pix, nest=False))
        for k, roll in enumerate(solver.rolls()):
            r_lab, pos, rot = solver.target(d, roll)
            if not solver.rigid_ok(pos, rot):
                continue
            for name, (_, seed) in SEED_CONFIGURATIONS.items():
                plain = solver.ik_from(seed, pos, rot)
                if plain is None:
                    continue
                cell.scene.kinematics(data, plain)
                contacts = cell.scene.contacts(data)
                if not contacts:
                    continue
                avoided = solver.ik_from(seed, pos, rot, avoid_collisions=True)
                if avoided is None:
                    continue
                cell.scene.kinematics(data, avoided)
                chk = cell.check(avoided, r_lab)
                if (
                    not cell.scene.in_collision(data)
                    and chk.position_error_mm <= 0.1
                    and chk.orientation_error_deg <= 0.05
                ):
                    yield -min(c[2] for c in contacts), pix, k, name


@pytest.mark.slow
def test_avoidance_case_is_the_deepest_of_the_search(cell):
    cases = sorted(_avoidance_cases(cell), reverse=True)
    assert len(cases) >= 2
    assert cases[0][1:] == (14, 0, "side_below")
