"""Benchmark the robot cell: pose solving, moves, and the Nside 19 reachability map.

Usage::

    PYTHONPATH=$PWD python scripts/bench_robot.py [--config fast] [--n-solves 200] [--json]
        [--map-nside 19] [--skip-map] [--workers N]

Pose solves run over uniformly random viewing directions in episode order: each solve starts
from the previous pose reached (as the environment does), with the default settings (the
closer of the first two valid rolls), with every roll (``max_solutions = n_rolls``), and cold
(no start configuration). The map is computed once into an empty temporary cache (cold) and
read back (cached). Timings are wall clock on this machine (other processes sharing the cores
slow them down); ``*_cpu_ms_*`` are this process's CPU time, which sharing does not inflate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ctgym.config import load_config
from ctgym.robot import RobotCell
from ctgym.robot.reachability import reachability_map


def _directions(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)  # (n, 3)


def bench_solves(cell: RobotCell, n: int, seed: int) -> dict:
    dirs = _directions(n, seed)
    out: dict = {}
    for label, kwargs in (("", {}), ("_all_rolls", {"max_solutions": cell.solver.n_rolls}), ("_cold", None)):
        q = cell.home_q
        times, cpu, reached = [], [], []
        for d in dirs:
            t0, c0 = time.perf_counter(), time.process_time()
            if kwargs is None:
                sol = cell.solve(d)
            else:
                sol = cell.solve(d, q_start=q, **kwargs)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            reached.append(sol is not None)
            if sol is not None and kwargs is not None:
                q = sol.q
        t = np.array(times) * 1e3
        r = np.array(reached)
        out[f"solve{label}_ms_median"] = float(np.median(t))
        out[f"solve{label}_cpu_ms_median"] = float(np.median(cpu) * 1e3)
        out[f"solve{label}_ms_p90"] = float(np.percentile(t, 90))
        out[f"solve{label}_reachable_ms_median"] = float(np.median(t[r])) if r.any() else float("nan")
        out[f"solve{label}_reached_fraction"] = float(r.mean())
    return out


def bench_moves(cell: RobotCell, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    q = cell.home_q
    plan_ms, motion_s, planners = [], [], []
    for d in _directions(n, seed + 1):
        sol = cell.solve(d, q_start=q)
        if sol is None:
            continue
        t0 = time.perf_counter()
        res = cell.move(q, sol, rng)
        plan_ms.append((time.perf_counter() - t0) * 1e3)
        if res is None:
            planners.append("none")
            continue
        planners.append(res.planner)
        motion_s.append(res.motion_s)
        q = res.path[-1]
    return {
        "move_ms_median": float(np.median(plan_ms)),
        "move_ms_p90": float(np.percentile(plan_ms, 90)),
        "motion_s_median": float(np.median(motion_s)),
        "moves": len(planners),
        "moves_rrtconnect": planners.count("rrtconnect"),
        "moves_blocked": planners.count("none"),
    }


def bench_map(cell: RobotCell, nside: int, workers: int | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rmap = reachability_map(cell, nside, cache_dir=tmp, n_workers=workers)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = reachability_map(cell, nside, cache_dir=tmp, n_workers=workers)
        cached = time.perf_counter() - t0
        assert np.array_equal(again.reachable, rmap.reachable)
    return {
        f"map_nside{nside}_s_cold": cold,
        f"map_nside{nside}_s_cached": cached,
        "reachable_fraction": rmap.reachable_fraction,
        "map_npix": rmap.npix,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="fast")
    ap.add_argument("--n-solves", type=int, default=200)
    ap.add_argument("--n-moves", type=int, default=60)
    ap.add_argument("--map-nside", type=int, default=19)
    ap.add_argument("--skip-map", action="store_true")
    ap.add_argument("--workers", type=int, default=None, help="map processes (default: usable cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    cell = RobotCell(load_config(args.config))
    result = {
        "config": args.config,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "build_s": time.perf_counter() - t0,
    }
    result.update(bench_solves(cell, args.n_solves, args.seed))
    result.update(bench_moves(cell, args.n_moves, args.seed))
    if not args.skip_map:
        result.update(bench_map(cell, args.map_nside, args.workers))
    if args.json:
        print(json.dumps(result))
    else:
        width = max(len(k) for k in result)
        for k, v in result.items():
            print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
