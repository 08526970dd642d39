"""The pose table: its configurations are valid poses, its kept plans are the live planner's and
collision-free, a foreign table is refused, and ``robot.pose_table: false`` is the arm of before."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from ctgym.cli import main
from ctgym.config import load_config
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.errors import RobotError
from ctgym.geometry import rotation_from_direction
from ctgym.robot import HOME_Q, RobotCell
from ctgym.robot.ik import ORIENTATION_TOL_DEG, POSITION_TOL_MM
from ctgym.robot.table import ROBOT_FOLDER, PoseTable, load_pose_table, pair_seed, table_path
from ctgym.sphere import Outcome

RECORD = Path(__file__).parent / "records" / "episode_before_pose_table.json"
FAST_EPISODE = {  # tiny, with little reconstruction work and cheap images (no calibration in tiny)
    "recon.loop_shape": 8,
    "recon.loop_iterations": 1,
    "recon.final_shape": 8,
    "recon.iterations": 2,
    "acquisition.budget": 14,
    "physics.scatter": False,
    "physics.polychromatic": False,
    "physics.supersample": 1,
}


@pytest.fixture(scope="module")
def tiny_cell():
    return RobotCell(load_config("tiny", {"robot.n_rolls": 4}))


@pytest.fixture(scope="module")
def table(tiny_cell, tmp_path_factory):
    folder = tmp_path_factory.mktemp("data")
    table, _ = load_pose_table(tiny_cell, 1, 2, data_folder=folder, n_workers=1)
    return table


def _cell_with(table, cell, folder) -> RobotCell:
    """A fresh cell of ``cell``'s config reading ``table`` from the data folder ``folder``."""
    table.save(table_path(cell, table.scout_nside, table.loop_nside, folder))
    return RobotCell(cell.config, data_folder=folder)


def _episode(overrides: dict, seed: int, data_folder=None):
    """The session of a tiny episode of random valid actions (seeded like the record's)."""
    env = RoboticCTEnv(config="tiny", sample="random:train:5", overrides=overrides)
    if data_folder is not None:  # as the env does with a measurement data set
        env._robot = RobotCell(env.config, data_folder=data_folder)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))
        done = term or trunc
    return env


def _records(session) -> list[dict]:
    return [
        {
            "phase": r.phase,
            "pixel": r.pixel,
            "outcome": int(r.outcome),
            "roll_rad": r.roll_rad,
            "q": list(r.q) if r.q is not None else None,
            "move_s": r.move_s,
        }
        for r in session.records
    ]


def test_table_configurations_reach_their_poses_and_pass_the_checks(tiny_cell, table):
    assert table.directions.shape == (48 + 12, 3) and table.q.shape == (60, 4, 7)
    valid = table.valid
    assert 0.2 < valid.mean() < 0.9  # some rolls put the hand in the beam, most directions have one
    assert np.isnan(table.q[~valid]).all() and np.isnan(table.errors[~valid]).all()
    for d, r in zip(*np.nonzero(valid), strict=True):
        chk = tiny_cell.check(table.q[d, r], rotation_from_direction(table.directions[d], table.rolls[r]))
        assert chk.position_error_mm <= POSITION_TOL_MM and chk.orientation_error_deg <= ORIENTATION_TOL_DEG
        assert chk.valid, (d, r, chk)  # joint limits, no contact, no arm geom in the beam
        assert table.entry_of(table.q[d, r]) == (d, r)
    # every sphere pixel is a row, found by its direction as the session asks for it
    assert table.direction_index(table.directions[7] * (1 + 1e-13)) == 7
    assert table.direction_index([0.6, 0.0, 0.8]) is None


def test_table_does_not_depend_on_the_number_of_workers(tiny_cell, table, tmp_path):
    two, _ = load_pose_table(tiny_cell, 1, 2, data_folder=tmp_path, n_workers=2)
    np.testing.assert_array_equal(two.q, table.q)
    assert two.key == table.key


def test_pose_picks_the_valid_roll_the_arm_reaches_quickest(tiny_cell, table, tmp_path):
    cell = _cell_with(table, tiny_cell, tmp_path)
    d = int(np.argmax(table.valid.sum(axis=1)))
    rolls = np.flatnonzero(table.valid[d])
    assert len(rolls) >= 2
    for r in rolls:
        near = table.q[d, r] + 0.01  # next to this roll's configuration
        assert cell.pose(table.directions[d], near).roll_rad == table.rolls[r]
    times = [cell.planner.segment_duration(HOME_Q, table.q[d, r]) for r in rolls]
    assert cell.pose(table.directions[d], HOME_Q).roll_rad == table.rolls[rolls[int(np.argmin(times))]]
    assert cell.pose([0.6, 0.0, 0.8], HOME_Q) is not None  # off the table: solved live


def test_a_table_of_another_key_is_refused_naming_both(tiny_cell, table, tmp_path, capsys):
    path = table_path(tiny_cell, 1, 2, tmp_path)
    dataclasses.replace(table, key="0123456789abcdef").save(path)
    with pytest.raises(RobotError, match="0123456789abcdef") as err:
        load_pose_table(tiny_cell, 1, 2, data_folder=tmp_path)
    assert table.key in str(err.value) and "ctgym robot-table" in str(err.value)
    assert PoseTable.load(path).key == "0123456789abcdef"  # left as it was, not rebuilt behind the data set

    # the CLI says so in one line and exits 2, before any work
    ds = tmp_path / "ds"
    assert main(["robot-table", "--config", "tiny", "--out", str(ds)]) == 0
    out = json.loads(capsys.readouterr().out)
    stored = Path(out["path"])
    assert stored.is_file() and stored.parent.name == ROBOT_FOLDER and out["file_bytes"] == stored.stat().st_size
    dataclasses.replace(PoseTable.load(stored), key="f" * 16).save(stored)
    assert main(["robot-table", "--config", "tiny", "--out", str(ds)]) == 2
    err_line = capsys.readouterr().err.strip()
    assert err_line.startswith("ctgym: error: the pose table") and "f" * 16 in err_line and "\n" not in err_line
    assert main(["robot-table", "--config", "nope", "--out", str(tmp_path / "other")]) == 2
    assert "nope" in capsys.readouterr().err and not (tmp_path / "other").exists()


def test_kept_plans_are_the_live_planners_and_collision_free(tiny_cell, table, tmp_path):
    """An episode's kept plans, replayed on a fresh cell (fresh planner state): the live plan of
    each pair with the pair's seed, collision-free; a second episode pays no pair again."""
    overrides = {**FAST_EPISODE, "robot.n_rolls": 4}
    _cell_with(table, tiny_cell, tmp_path)  # the episode's cell reads the module's table (same key)
    first = _episode(overrides, seed=2, data_folder=tmp_path)
    cell = first._robot
    files = sorted((tmp_path / ROBOT_FOLDER / "plans").glob("*/*.json"))
    assert files and cell.plans.stats["planned"] == len(files)
    fresh = RobotCell(cell.config)
    table = cell.table
    for f in files:
        entry = json.loads(f.read_text())
        q_from, q_to = np.array(entry["q_from"]), np.array(entry["q_to"])
        assert table.entry_of(q_from) is not None or np.array_equal(q_from, HOME_Q)
        d, r = table.entry_of(q_to)
        seed = pair_seed(q_from, q_to)
        quickest = table.rolls_by_time(d, q_from, fresh.planner)
        if entry.get("blocked"):
            assert all(fresh.planner.plan(q_from, table.q[d, k], seed) is None for k in quickest)
            continue
        path = np.array(entry["path"])
        live = fresh.planner.plan(q_from, table.q[d, entry["roll"]], seed)
        assert live is not None and live[1] == entry["planner"]
        np.testing.assert_allclose(path, live[0], rtol=0, atol=1e-12)
        assert entry["motion_s"] == fresh.planner.duration(path)
        np.testing.assert_array_equal(path[0], q_from)
        np.testing.assert_array_equal(path[-1], table.q[d, entry["roll"]])
        assert fresh.planner.path_clear(path)
        for k in quickest[: quickest.index(entry["roll"])]:  # rolls tried before it were blocked
            if k != r:
                assert fresh.planner.plan(q_from, table.q[d, k], seed) is None

    again = _episode(overrides, seed=2, data_folder=tmp_path)
    assert again._robot.plans.stats["planned"] == 0 and again._robot.plans.stats["disk"] == len(files)
    assert _records(again.session) == _records(first.session)


def test_a_move_from_off_the_table_is_planned_live_and_not_kept(tiny_cell, table, tmp_path):
    cell = _cell_with(table, tiny_cell, tmp_path)
    d = int(np.argmax(table.valid.sum(axis=1)))
    target = cell.pose(table.directions[d], HOME_Q)
    rng = np.random.default_rng(0)
    cell.move(HOME_Q, target, rng)
    assert cell.plans.stats["planned"] == 1
    cell.move(HOME_Q, target, rng)  # the same pair again: served
    assert cell.plans.stats == {"memory": 1, "disk": 0, "planned": 1}
    off = HOME_Q + 0.02  # where a hardware failure could have stopped the arm
    move = cell.move(off, cell.pose(table.directions[d], off), rng)
    assert move is not None and cell.plans.stats["planned"] == 1
    assert len(list((tmp_path / ROBOT_FOLDER / "plans").glob("*/*.json"))) == 1  # only the move from home
    np.testing.assert_array_equal(move.path[0], off)


def test_pose_table_false_gives_the_episode_of_the_code_before_it():
    """The record was made by the code before the pose table (``RECORD``'s ``about``)."""
    record = json.loads(RECORD.read_text())
    env = _episode({**record["overrides"], "robot.pose_table": False}, seed=record["seed"])
    got = _records(env.session)
    assert len(got) == len(record["records"])
    for rec, want in zip(got, record["records"], strict=True):
        assert (rec["phase"], rec["pixel"], rec["outcome"]) == (want["phase"], want["pixel"], want["outcome"])
        for key in ("roll_rad", "q", "move_s"):
            if want[key] is None:
                assert rec[key] is None
            else:
                np.testing.assert_allclose(rec[key], want[key], rtol=0, atol=1e-9, err_msg=key)
    assert {r["outcome"] for r in got} >= {Outcome.ACQUIRED, Outcome.UNREACHABLE, Outcome.HARDWARE_FAILURE}
    assert env.session.measurement_time_s == pytest.approx(record["measurement_time_s"], abs=1e-9)
    np.testing.assert_allclose(env.session.q, record["q_end"], rtol=0, atol=1e-9)
    assert env.np_random.random() == record["next_draw"]  # the episode's generator advanced as before
