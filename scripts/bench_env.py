"""Environment steps per second at the fast scale, one env and vectorised, cache warm.

    python scripts/bench_env.py --config fast [--steps 40] [--n-envs 2] [--json]

The measurement cache is warmed by a first episode with the same seed on a fixed sample, so the
timed episode re-uses the simulated and calibrated images (as training on a fixed sample does);
what remains per step is the motion plan, the reconstruction update, segmentation, re-scoring
and the observation.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def _rollout(env, seed: int, steps: int) -> int:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    done = 0
    for _ in range(steps):
        mask = env.unwrapped.action_masks()
        _, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(mask))))
        done += 1
        if terminated or truncated:
            break
    return done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="fast")
    parser.add_argument("--sample", default="paper-1")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1 if args.n_envs > 1 else 2)

    import gymnasium as gym

    import ctgym  # noqa: F401

    env = gym.make("ctgym/RoboticCT-v0", config=args.config, sample=args.sample)
    _rollout(env, 0, args.steps)  # warm the cache
    t = time.perf_counter()
    n = _rollout(env, 0, args.steps)
    steps_per_s = n / (time.perf_counter() - t)
    env.close()

    from agents.train import make_vec_env

    vec = make_vec_env(args.n_envs, subprocess=True, config=args.config, sample=args.sample, seed=0)

    def vec_steps(k: int) -> int:
        vec.seed(0)
        vec.reset()
        rng = np.random.default_rng(0)  # the same actions in both rounds: the second hits the cache
        count = 0
        for _ in range(k):
            masks = np.stack(vec.env_method("action_masks"))
            actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
            vec.step(actions)
            count += args.n_envs
        return count

    vec_steps(args.steps)  # warm the caches
    t = time.perf_counter()
    n_vec = vec_steps(args.steps)
    steps_per_s_vec = n_vec / (time.perf_counter() - t)
    vec.close()
    result = {"config": args.config, "steps_per_s": steps_per_s, "steps_per_s_vec": steps_per_s_vec,
              "n_envs": args.n_envs}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{'figure':<20}{'value':>10}")
    for k, v in result.items():
        print(f"{k:<20}{v:>10.2f}" if isinstance(v, float) else f"{k:<20}{v!s:>10}")


if __name__ == "__main__":
    main()
