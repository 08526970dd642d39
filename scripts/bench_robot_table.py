"""The pose table against IK from the current configuration: the sampler's episodes, paired by sample.

Usage::

    PYTHONPATH=$PWD python scripts/bench_robot_table.py [--config fast] [--samples random:test:0-7]
        [--seed 0] [--store DIR] [--rows DIR] [--json]

On each sample the sampler (``inverse-power``, the config's budget, policy seed ``--seed``)
plays three episodes through the environment:

* ``ik``: ``robot.pose_table: false``, IK from the current configuration at every attempt (the
  arm before the table);
* ``table``: the pose table, its moves planned live on their first use and kept (what a run on
  samples never seen before pays);
* ``repeat``: the same episode again on the table: every move the first one met is served from
  the kept plans and the scout scan is restored, as on a training pool read from a data set.

All three read one measurement data set (``--store``, default a temporary folder; images do not
depend on ``robot.pose_table``), so each image is simulated once; the pose table is read from the
cache or built first, and its time is reported apart. No final reconstruction is computed.

``--sequences N`` adds the arm alone, without images or episodes: from home the scout scan
(every scout pixel in order, as ``AcquisitionSession`` attempts them) and after it ``N`` random
sequences of 35 loop pixels (seed 1), with and without the table; motion seconds of the scan and
of each sequence, paired.

Figures per episode: ``measurement_time_s`` (motion plus exposures), ``reachable_fraction``
(attempted poses that were reachable, over attempted; scout included), and ms per attempted pose
of the ``ik`` and ``motion`` phases of ``AcquisitionSession.timings`` (the poses of a restored
scout scan are not attempted again and not counted). The table gives the mean of each arm and the
paired difference (table minus IK, and the ratio of measurement times) with 95 % Student-t
intervals over the samples. Wall times depend on what else runs on the machine.

``--rows DIR`` writes each sample's row to ``DIR/<sample>.json`` as it finishes and skips the
samples already there, so a long run resumes where it stopped; the table is over every row of
the samples asked for.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ctgym.benchmark.report import interval
from ctgym.config import load_config
from ctgym.dataset_build import store_pose_table
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.outdir import write_atomic
from ctgym.policies import build_policy, parse_policy
from ctgym.samples import sample_names
from ctgym.sphere import Outcome

ARMS = ("ik", "table", "repeat")
FIGURES = ("measurement_time_s", "reachable_fraction", "ik_ms_per_pose", "motion_ms_per_pose")


def _play(env: RoboticCTEnv, config, seed: int) -> dict:
    """One sampler episode on ``env``'s fixed sample: the figures of the module docstring."""
    policy = build_policy(parse_policy("inverse-power"), config=config, seed=seed)
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    session = env.session
    done = session.n_acquired >= config.acquisition.budget
    while not done:
        action, _ = policy.predict(obs, deterministic=False)
        obs, _, terminated, truncated, _ = env.step(int(action))
        done = terminated or truncated
    records = session.records
    timed = [r for r in records if not (session.scout_replayed and r.phase == "scout")]
    reachable = sum(1 for r in records if r.outcome != Outcome.UNREACHABLE)
    plans = session.robot.plans.stats if session.robot.plans is not None else {}
    return {
        "measurement_time_s": float(session.measurement_time_s),
        "reachable_fraction": reachable / len(records),
        "ik_ms_per_pose": 1e3 * session.timings["ik"] / len(timed),
        "motion_ms_per_pose": 1e3 * session.timings["motion"] / len(timed),
        "attempted": len(records),
        "acquired": session.n_acquired,
        "timed_poses": len(timed),
        "scout_replayed": bool(session.scout_replayed),
        "plans": dict(plans),
        "wall_s": time.perf_counter() - t0,
    }


def _arm_alone(cell, sequences: list[np.ndarray]) -> tuple[float, list[float]]:
    """Motion seconds of the scout scan from home, and of each loop-pixel sequence after it."""
    from ctgym.acquisition import _stable_seed
    from ctgym.sphere import ScoreMap

    sph = cell.config.sphere
    rng = np.random.default_rng(0)

    def visit(q, directions, seeds):
        total = 0.0
        for direction, seed in zip(directions, seeds, strict=True):
            pose = cell.pose(direction, q)
            move = cell.move(q, pose, rng, planner_seed=seed) if pose is not None else None
            if move is not None:
                total, q = total + move.motion_s, np.asarray(move.path[-1])
        return total, q

    coarse = ScoreMap(sph.scout_nside).directions()
    scout_s, q = visit(cell.home_q, coarse, [_stable_seed("scout", p) for p in range(len(coarse))])
    dense = ScoreMap(sph.loop_nside)
    loops = [visit(q, dense.direction(seq), [None] * len(seq))[0] for seq in sequences]
    return scout_s, loops


def arm_alone(config: str, n: int) -> dict:
    """``--sequences``: the scout scan's and ``n`` loop sequences' motion, IK against the table."""
    from ctgym.robot import RobotCell

    base = load_config(config)
    rng = np.random.default_rng(1)
    npix = 12 * base.sphere.loop_nside**2
    sequences = [rng.choice(npix, 35, replace=False) for _ in range(n)]
    out = {}
    for arm, cfg in (("ik", load_config(config, {"robot.pose_table": False})), ("table", base)):
        scout_s, loops = _arm_alone(RobotCell(cfg), sequences)
        out[arm] = {"scout_motion_s": scout_s, "loop_motion_s": loops}
    diffs = np.array(out["table"]["loop_motion_s"]) - np.array(out["ik"]["loop_motion_s"])
    out["loop_table_minus_ik"] = interval(diffs)
    return out


def run(config: str, samples: str, seed: int, store: Path, rows_dir: Path | None = None) -> dict:
    base = load_config(config)
    t0 = time.perf_counter()
    table = store_pose_table(base, store)  # read from the cache or built, then kept in the data set
    table["seconds_here"] = time.perf_counter() - t0
    configs = {"ik": load_config(config, {"robot.pose_table": False}), "table": base}
    rows = []
    for name in sample_names(samples):
        done = None if rows_dir is None else rows_dir / f"{name.replace(':', '-')}.json"
        if done is not None and done.is_file():
            row = json.loads(done.read_text())
            if row.get("config") != base.name or row.get("seed") != seed:
                raise SystemExit(f"{done} holds a row of config {row.get('config')!r} seed {row.get('seed')!r}")
            rows.append(row)
            continue
        row = {"sample": name, "config": base.name, "seed": seed}
        for arm in ("ik", "table"):
            env = RoboticCTEnv(config=configs[arm], sample=name, measurement_store=str(store))
            row[arm] = _play(env, configs[arm], seed)
            if arm == "table":
                row["repeat"] = _play(env, configs[arm], seed)  # the same env: its plans in memory
        rows.append(row)
        if done is not None:
            write_atomic(done, json.dumps(row, indent=2, allow_nan=False))
        print(f"{name}: " + ", ".join(f"{a} {row[a]['wall_s']:.0f} s" for a in ARMS), file=sys.stderr)
    return {"config": base.name, "samples": samples, "seed": seed, "table": table, "rows": rows}


def summarise(result: dict) -> dict:
    """Mean [95 % interval] of each arm's figures and of the paired differences and ratio."""
    rows = result["rows"]
    out: dict = {}
    for fig in FIGURES:
        vals = {a: np.array([r[a][fig] for r in rows]) for a in ARMS}
        out[fig] = {a: interval(v) for a, v in vals.items()}
        out[fig]["table - ik"] = interval(vals["table"] - vals["ik"])
        out[fig]["repeat - ik"] = interval(vals["repeat"] - vals["ik"])
    times = {a: np.array([r[a]["measurement_time_s"] for r in rows]) for a in ARMS}
    out["measurement_time_ratio"] = interval(times["table"] / times["ik"])
    return out


def _cell(mean_half) -> str:
    mean, half = mean_half
    return f"{mean:.4g}" if half is None else f"{mean:.4g} [{mean - half:.4g}, {mean + half:.4g}]"


def table_text(result: dict, summary: dict) -> str:
    n = len(result["rows"])
    t = result["table"]
    lines = [
        f"{result['config']}, {n} samples ({result['samples']}), sampler seed {result['seed']}; "
        f"mean [95 % interval], paired by sample",
        "",
        "| figure | IK from the current q | table, first visit | table, repeat visit | table - IK | repeat - IK |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for fig in FIGURES:
        s = summary[fig]
        cells = [_cell(s[k]) for k in ("ik", "table", "repeat", "table - ik", "repeat - ik")]
        lines.append(f"| {fig} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"measurement time, table / IK: {_cell(summary['measurement_time_ratio'])}",
        f"pose table: {t['directions']} directions x {t['rolls']} rolls, {t['valid_entries']} valid entries, "
        f"{t['file_bytes'] / 1e6:.2f} MB, read or built in {t['seconds']:.1f} s; loop sphere reachable "
        f"{100 * t['loop_reachable_fraction']:.1f} %",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="fast")
    ap.add_argument("--samples", default="random:test:0-7", help="sample set or name (default: random:test:0-7)")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's seed and the episodes' (default: 0)")
    ap.add_argument("--store", default=None, help="measurement data set folder (default: a temporary one)")
    ap.add_argument("--rows", default=None, help="folder of per-sample rows: written as they finish, reused on rerun")
    ap.add_argument("--json", action="store_true", help="print the rows and the summary as JSON")
    ap.add_argument("--sequences", type=int, default=0, help="also the arm alone on N loop sequences (default: 0)")
    ap.add_argument("--skip-episodes", action="store_true", help="only the arm alone (with --sequences)")
    args = ap.parse_args()
    rows_dir = None if args.rows is None else Path(args.rows)
    if rows_dir is not None:
        rows_dir.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    if args.sequences:
        out["arm_alone"] = arm_alone(args.config, args.sequences)
    if not args.skip_episodes:
        if args.store is not None:
            result = run(args.config, args.samples, args.seed, Path(args.store), rows_dir)
        else:
            with tempfile.TemporaryDirectory(prefix="bench-robot-table-") as tmp:
                result = run(args.config, args.samples, args.seed, Path(tmp), rows_dir)
        out.update(result, summary=summarise(result))
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=False))
        return
    if "arm_alone" in out:
        a = out["arm_alone"]
        print(
            f"arm alone: scout scan motion {a['ik']['scout_motion_s']:.2f} s with IK, "
            f"{a['table']['scout_motion_s']:.2f} s with the table; {args.sequences} loop sequences of 35 pixels "
            f"{np.mean(a['ik']['loop_motion_s']):.2f} s and {np.mean(a['table']['loop_motion_s']):.2f} s, "
            f"table - IK {_cell(a['loop_table_minus_ik'])} s\n"
        )
    if "rows" in out:
        print(table_text(out, out["summary"]))


if __name__ == "__main__":
    main()
