"""Environment steps per second, one env and vectorised, with the measurement cache warm.

    python scripts/bench_env.py --config fast [--steps 30] [--n-envs 2] [--json]

Each env (a ``SubprocVecEnv`` worker for the vectorised figure) plays a warm-up episode with a
fixed seed on a fixed sample and then the same episode again, timed: the second one re-uses the
simulated and calibrated images, as training on a fixed sample does. What remains per step is
the motion plan (IK and path), the reconstruction update, segmentation, re-scoring, the quality
term of the reward and the observation.

Figures (steps/s count env steps; the vectorised ones all envs' steps):

* ``steps_per_s``, ``steps_per_s_vec``: ``step`` calls only -- ``--steps`` is kept below an
  episode's length so that no episode ends (and auto-resets) inside the timed loop;
* ``reset_s``, ``reset_s_vec``: one ``reset`` (the scout scan: about a hundred poses planned,
  a 30-iteration reconstruction), timed on its own;
* ``episode_steps_per_s``, ``episode_steps_per_s_vec``: the rate over reset plus steps, what
  training with episodes of ``--steps`` steps would see;
* ``train_steps_per_s``: ``--n-envs`` workers playing whole episodes (random valid actions,
  auto-resets included) on samples drawn from the training pool ``--pool``, for
  ``--pool-steps`` steps of all envs together, as training sees it (reading the measurement
  data set ``--store`` when given, as training with ``env.measurement_store`` does);
* ``fresh_steps_per_s``: the same on samples never seen before (``--fresh``, train-split
  members outside the pool), so nothing is cached.

``--soak STEPS``: memory over a training-like run instead: ``--config`` (e.g. ``tiny``) with a
new random sample every episode, random valid actions, ``STEPS`` steps in all (resets not
counted). Prints resident memory (RSS, MB) and the number of live torch tensors every
``--soak-every`` steps (on stderr with ``--json``), and the growth of RSS from the end of the
first 100 steps to the end::

    nice python scripts/bench_env.py --config tiny --soak 10000 [--soak-every 500] [--json]

``--breakdown STEPS``: where the time of a training step goes instead, one env and one torch
thread on the pool (``--store`` read when given), whole episodes, resets included: ms per step of
the sample's truth and masks, the IK, the motion plan, the image (served or simulated and
calibrated), the scout's restore, the reconstruction update, the re-scoring, the reward's quality
term and the rest, and the rate ``--n-envs`` such workers would reach, with and without
everything but the IK and motion plan::

    python scripts/bench_env.py --config fast --breakdown 400 --store data/fast-pool

Torch threads: the single env gets every core; each of ``--n-envs`` workers gets
``cores // n_envs`` (``agents.train.make_vec_env``), so the two figures use the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch


def _single(config: str, sample: str, steps: int) -> dict:
    import gymnasium as gym

    import ctgym  # noqa: F401

    env = gym.make("ctgym/RoboticCT-v0", config=config, sample=sample)

    def episode() -> tuple[float, float, int]:
        t0 = time.perf_counter()
        env.reset(seed=0)
        t1 = time.perf_counter()
        rng = np.random.default_rng(0)
        n = 0
        for _ in range(steps):
            mask = env.unwrapped.action_masks()
            _, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(mask))))
            n += 1
            if terminated or truncated:
                break
        return t1 - t0, time.perf_counter() - t1, n

    episode()  # warm the caches
    reset_s, steps_s, n = episode()
    env.close()
    return {
        "steps_per_s": n / steps_s,
        "reset_s": reset_s,
        "episode_steps_per_s": n / (reset_s + steps_s),
        "steps_timed": n,
    }


def _vectorised(config: str, sample: str, steps: int, n_envs: int) -> dict:
    from ctgym.agents.train import make_vec_env

    vec = make_vec_env(n_envs, subprocess=True, config=config, sample=sample, seed=0)

    def episode() -> tuple[float, float, int]:
        vec.seed(0)
        t0 = time.perf_counter()
        vec.reset()
        t1 = time.perf_counter()
        rng = np.random.default_rng(0)  # the same actions in both rounds: the second hits the cache
        n = 0
        for _ in range(steps):
            masks = np.stack(vec.env_method("action_masks"))
            actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
            _, _, dones, _ = vec.step(actions)
            n += n_envs
            if dones.any():
                raise RuntimeError(
                    f"an episode ended within {steps} steps (auto-reset in the timed loop): lower --steps"
                )
        return t1 - t0, time.perf_counter() - t1, n

    episode()
    reset_s, steps_s, n = episode()
    vec.close()
    return {"steps_per_s_vec": n / steps_s, "reset_s_vec": reset_s, "episode_steps_per_s_vec": n / (reset_s + steps_s)}


def _pool_rate(
    config: str, samples: str, steps: int, n_envs: int, seed: int, store: str | None = None, update_every: int = 1
) -> float:
    """Env steps per second of ``n_envs`` workers over whole episodes on ``samples``, resets included."""
    from ctgym.agents.train import make_vec_env

    kwargs = {"update_every": update_every} if update_every != 1 else {}  # the code before the key ran K = 1
    vec = make_vec_env(
        n_envs, subprocess=True, config=config, sample=samples, seed=seed, measurement_store=store, **kwargs
    )
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    vec.reset()
    n = 0
    while n < steps:
        masks = np.stack(vec.env_method("action_masks"))
        vec.step(np.array([rng.choice(np.flatnonzero(m)) for m in masks]))
        n += n_envs
    rate = n / (time.perf_counter() - t0)
    vec.close()
    return rate


def _breakdown(config: str, samples: str, steps: int, store: str | None, update_every: int = 1) -> dict:
    """Where a training step's time goes: one env, one torch thread, whole episodes on
    ``samples`` (random valid actions, resets included), ``AcquisitionSession.timings`` summed
    over the episodes. Returns ms per env step of each phase, split into the part spent in
    ``reset`` (amortised over the steps) and in ``step``; ``other`` is the rest of the wall time
    (observation, reward, masks, the session's set-up, the disc update)."""
    from collections import Counter

    import gymnasium as gym

    import ctgym  # noqa: F401
    from ctgym.acquisition import PHASES

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    kwargs = {"update_every": update_every} if update_every != 1 else {}
    env = gym.make("ctgym/RoboticCT-v0", config=config, sample=samples, measurement_store=store, **kwargs)
    rng = np.random.default_rng(0)
    wall = {"reset": 0.0, "step": 0.0}
    spent = {"reset": Counter(), "step": Counter()}
    n, episodes, done = 0, 0, True
    after_reset: Counter = Counter()  # the current session's timings at the end of its reset
    while True:
        session = env.unwrapped.session
        if done and session is not None:  # the episode ends: its loop phases, before reset drops it
            spent["step"].update(Counter(session.timings) - after_reset)
        if done and n >= steps:
            break
        if done:
            t0 = time.perf_counter()
            env.reset(seed=episodes)
            wall["reset"] += time.perf_counter() - t0
            after_reset = Counter(env.unwrapped.session.timings)
            spent["reset"].update(after_reset)
            episodes += 1
        mask = env.unwrapped.action_masks()
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(mask))))
        wall["step"] += time.perf_counter() - t0
        done = terminated or truncated
        n += 1
    env.close()
    torch.set_num_threads(threads)
    rows = []
    for phase in (*PHASES, "other"):
        row = {"phase": phase}
        for part in ("reset", "step"):
            t = wall[part] - sum(spent[part].values()) if phase == "other" else spent[part][phase]
            row[f"{part}_ms"] = 1e3 * t / n
        row["total_ms"] = row["reset_ms"] + row["step_ms"]
        rows.append(row)
    total_ms = 1e3 * (wall["reset"] + wall["step"]) / n
    robot_ms = sum(r["total_ms"] for r in rows if r["phase"] in ("ik", "motion"))
    return {
        "samples": samples,
        "store": store,
        "update_every": update_every,
        "steps": n,
        "episodes": episodes,
        "ms_per_step": total_ms,
        "robot_ms_per_step": robot_ms,
        "phases": rows,
    }


def _print_breakdown(b: dict, n_envs: int) -> None:
    print(f"{b['steps']} steps, {b['episodes']} episodes on {b['samples']} (store: {b['store']}), one torch thread")
    print(f"{'phase':<12}{'reset ms':>10}{'step ms':>10}{'ms/step':>10}{'share':>8}")
    for r in b["phases"]:
        share = 100 * r["total_ms"] / b["ms_per_step"]
        print(f"{r['phase']:<12}{r['reset_ms']:>10.1f}{r['step_ms']:>10.1f}{r['total_ms']:>10.1f}{share:>7.1f}%")
    print(f"{'all':<12}{'':>10}{'':>10}{b['ms_per_step']:>10.1f}")
    print(
        f"{n_envs} workers at this rate: {n_envs * 1e3 / b['ms_per_step']:.1f} steps/s; with only the IK and the "
        f"motion plan left: {n_envs * 1e3 / b['robot_ms_per_step']:.1f} steps/s"
    )


def _rss_mb() -> float:
    """Resident memory of this process now, MB (Linux ``/proc``)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _live_tensors() -> int:
    import gc
    import warnings

    gc.collect()
    with warnings.catch_warnings():  # isinstance on some of torch's lazy module attributes warns
        warnings.simplefilter("ignore")
        return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor))


def _soak(config: str, steps: int, every: int, echo: bool) -> dict:
    """Random samples, random valid actions: RSS and live tensors every ``every`` steps."""
    import gymnasium as gym

    import ctgym  # noqa: F401

    env = gym.make("ctgym/RoboticCT-v0", config=config, sample="random")
    rng = np.random.default_rng(0)
    rows, episodes, done, n = [], 0, True, 0
    t0 = time.perf_counter()
    marks = sorted({100, *range(every, steps + 1, every), steps})
    while n < steps:
        if done:
            env.reset(seed=episodes)
            episodes += 1
        mask = env.unwrapped.action_masks()
        _, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(mask))))
        done = terminated or truncated
        n += 1
        if n in marks:
            rows.append(
                {
                    "step": n,
                    "episodes": episodes,
                    "rss_mb": _rss_mb(),
                    "live_tensors": _live_tensors(),
                    "s": time.perf_counter() - t0,
                }
            )
            r = rows[-1]
            # with --json the table goes to stderr, so a long soak is not blind
            print(
                f"{r['step']:>7}{r['episodes']:>10}{r['rss_mb']:>10.1f}{r['live_tensors']:>10}{r['s']:>9.1f}",
                file=sys.stdout if echo else sys.stderr,
                flush=True,
            )
    env.close()
    base = next(r for r in rows if r["step"] >= min(100, steps))
    return {
        "config": config,
        "steps": steps,
        "episodes": episodes,
        "rss_growth_pct": 100 * (rows[-1]["rss_mb"] / base["rss_mb"] - 1),
        "rows": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="fast")
    parser.add_argument("--sample", default="paper-1")
    parser.add_argument("--steps", type=int, default=30, help="timed steps per env (below an episode's length)")
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--pool", default="random:train:0-63", help="training pool of train_steps_per_s")
    parser.add_argument("--fresh", default="random:train:50000-99999", help="never-seen samples of fresh_steps_per_s")
    parser.add_argument("--store", default=None, help="measurement data set the pool figure reads (ctgym dataset)")
    parser.add_argument("--pool-steps", type=int, default=120, help="steps (all envs) of the pool figures; 0: skip")

    parser.add_argument(
        "--breakdown", type=int, default=0, metavar="STEPS", help="time per phase over STEPS pool steps instead"
    )
    parser.add_argument("--soak", type=int, default=0, metavar="STEPS", help="memory soak of STEPS steps instead")
    parser.add_argument("--soak-every", type=int, default=500, help="soak: a table row every this many steps")
    parser.add_argument("--update-every", type=int, default=1, help="env.update_every of the pool figures")
    parser.add_argument("--pool-only", action="store_true", help="only the pool figures (train and fresh)")
    parser.add_argument("--no-fresh", action="store_true", help="leave out fresh_steps_per_s")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    torch.set_num_threads(cores)
    if args.soak:
        if not args.json:
            print(f"{'step':>7}{'episodes':>10}{'RSS MB':>10}{'tensors':>10}{'s':>9}", flush=True)
        soak = _soak(args.config, args.soak, max(1, args.soak_every), echo=not args.json)
        if args.json:
            print(json.dumps(soak, allow_nan=False))
            return
        print(f"RSS growth from step 100 to step {soak['steps']}: {soak['rss_growth_pct']:+.1f} %")
        return
    if args.breakdown:
        b = _breakdown(args.config, args.pool, args.breakdown, args.store, args.update_every)
        b.update(config=args.config, n_envs=args.n_envs)
        b["steps_per_s_n_envs"] = args.n_envs * 1e3 / b["ms_per_step"]
        b["robot_only_steps_per_s_n_envs"] = args.n_envs * 1e3 / b["robot_ms_per_step"]
        if args.json:
            print(json.dumps(b, allow_nan=False))
        else:
            _print_breakdown(b, args.n_envs)
        return
    result = {"config": args.config, "cores": cores, "n_envs": args.n_envs}
    if not args.pool_only:
        result.update(_single(args.config, args.sample, args.steps))
        result.update(_vectorised(args.config, args.sample, args.steps, args.n_envs))
    if args.pool_steps > 0:
        from ctgym.samples import sample_names

        result.update(
            train_pool=args.pool,
            train_pool_samples=len(sample_names(args.pool)),
            train_store=args.store,  # the data set read (None: every image simulated as it comes)
            update_every=args.update_every,
            pool_steps=args.pool_steps,
        )
        k = args.update_every
        result["train_steps_per_s"] = _pool_rate(
            args.config, args.pool, args.pool_steps, args.n_envs, 0, args.store, update_every=k
        )
        if args.no_fresh:
            return _emit(result, args.json)
        result["fresh_pool"] = args.fresh
        result["fresh_steps_per_s"] = _pool_rate(
            args.config, args.fresh, args.pool_steps, args.n_envs, seed=1, update_every=k
        )
    _emit(result, args.json)


def _emit(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, allow_nan=False))
        return
    print(f"{'figure':<26}{'value':>10}")
    for k, v in result.items():
        print(f"{k:<26}{v:>10.2f}" if isinstance(v, float) else f"{k:<26}{v!s:>10}")


if __name__ == "__main__":
    main()
