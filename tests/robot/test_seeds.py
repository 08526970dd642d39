"""The fixed IK seeds: the derivation gives configurations of the family, and the table is its output."""

from __future__ import annotations

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.errors import RobotError
from ctgym.robot import build_scene
from ctgym.robot.scene import LAB_TO_WORLD
from ctgym.robot.seeds import SEED_AXES, SEED_CONFIGURATIONS, derive_seed_configuration, derive_seed_configurations


def _margin(scene, q) -> float:
    lo, hi = scene.joint_limits[:6].T
    return float(np.min(np.minimum(q[:6] - lo, hi - q[:6])))


def test_derived_seed_holds_the_sample_at_the_isocentre_clear_and_far_from_the_limits(cell):
    scene = cell.scene
    q = derive_seed_configuration(scene, SEED_AXES["side"], np.random.default_rng(7), n_starts=20)
    assert q.shape == (7,) and q[6] == 0.0
    lo, hi = scene.joint_limits.T
    assert np.all(q >= lo) and np.all(q <= hi)
    r_lab, t_mm = cell.sample_pose(q)
    assert np.linalg.norm(t_mm) < 1.0
    holder = -(LAB_TO_WORLD @ r_lab)[:, 2]
    assert np.degrees(np.arccos(np.clip(holder @ np.array(SEED_AXES["side"]), -1, 1))) < 0.5
    scene.kinematics(cell.planner.data, q)
    assert not scene.in_collision(cell.planner.data)
    # 20 starts and the SLSQP refinement reach the margin of the 400-start table entry.
    assert _margin(scene, q) == pytest.approx(_margin(scene, np.array(SEED_CONFIGURATIONS["side"][1])), abs=1e-3)


def test_derivation_raises_when_the_isocentre_is_out_of_reach():
    far = build_scene(load_config("fast", {"robot.isocentre_m": (2.0, 0.0, 0.45)}))
    with pytest.raises(RobotError, match="holder axis"):
        derive_seed_configuration(far, SEED_AXES["above"], np.random.default_rng(0), n_starts=5)


@pytest.mark.slow
def test_table_is_what_the_derivation_gives(cell):
    derived = derive_seed_configurations(cell.scene)
    assert derived.keys() == SEED_CONFIGURATIONS.keys()
    for name, (axis, q) in SEED_CONFIGURATIONS.items():
        assert derived[name][0] == axis, name
        np.testing.assert_allclose(derived[name][1], q, atol=2e-4, err_msg=name)
