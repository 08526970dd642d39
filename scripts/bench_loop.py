"""Time the acquisition loop: scout scan, one loop iteration, a whole episode.

    python scripts/bench_loop.py --config fast [--budget 120] [--json]

One loop iteration is what ``AcquisitionSession.step`` does for an acquired pose: plan and
move, simulate, calibrate, warm-started reconstruction update, segmentation, re-scoring every
acquired pose and the disc update. The policy is the paper's inverse-power sampler.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="fast")
    parser.add_argument("--sample", default="paper-1")
    parser.add_argument("--budget", type=int, default=None, help="images in the pool at the end")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from ctgym.acquisition import AcquisitionSession
    from ctgym.config import load_config
    from ctgym.observation import build_observation
    from ctgym.policies import build_policy
    from ctgym.robot import RobotCell
    from ctgym.samples import get_sample
    from ctgym.sphere import Outcome

    cfg = load_config(args.config, {"acquisition.budget": args.budget} if args.budget else None)
    sample = get_sample(args.sample)
    t0 = time.perf_counter()
    robot = RobotCell(cfg)
    setup_s = time.perf_counter() - t0
    session = AcquisitionSession(cfg, sample, np.random.default_rng(args.seed), robot=robot)
    t0 = time.perf_counter()
    session.scout()
    scout_s = time.perf_counter() - t0
    policy = build_policy("inverse-power", config=cfg, seed=args.seed)
    iteration_s = []
    t_loop = time.perf_counter()
    while session.n_acquired < cfg.acquisition.budget:
        obs = build_observation(session, cfg.acquisition.budget)
        if not obs["action_mask"].any():
            break
        action, _ = policy.predict(obs)
        t = time.perf_counter()
        result = session.step(int(action))
        if result.outcome == Outcome.ACQUIRED:
            iteration_s.append(time.perf_counter() - t)
    loop_s = time.perf_counter() - t_loop
    t = time.perf_counter()
    session.final_reconstruction()
    final_s = time.perf_counter() - t
    result = {
        "config": cfg.name,
        "device": cfg.device,
        "pool_images": session.n_acquired,
        "scout_images": sum(1 for r in session.records if r.phase == "scout" and r.outcome == Outcome.ACQUIRED),
        "robot_setup_s": setup_s,
        "scout_s": scout_s,
        "iteration_s_median": float(np.median(iteration_s)) if iteration_s else float("nan"),
        "iteration_s_p90": float(np.percentile(iteration_s, 90)) if iteration_s else float("nan"),
        "loop_s": loop_s,
        "final_recon_s": final_s,
        "episode_s": scout_s + loop_s + final_s,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"acquisition loop, config {cfg.name!r}, sample {args.sample!r}, {args.threads} threads")
    print(f"{'figure':<24}{'value':>12}")
    for key, value in result.items():
        if isinstance(value, float):
            print(f"{key:<24}{value:>12.3f}")
        else:
            print(f"{key:<24}{value!s:>12}")


if __name__ == "__main__":
    main()
