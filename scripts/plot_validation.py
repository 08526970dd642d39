"""A training run's validation curve, with baselines played on the same validation episodes.

Usage::

    python scripts/plot_validation.py runs/train/NAME [--baselines inverse-power,random]
        [--out runs/train/NAME/validation.png] [--json]

``ctgym train`` validates on fixed episodes: episode ``k`` of each validation is the run's
``k``-th validation sample with seed ``seed + k`` (``ctgym.agents.train.FixedSamples``). This
script plays each baseline on exactly those episodes (stochastic, as the benchmark plays it)
and draws the run's mean validation return per step count, its 95 % interval (Student's t over
the episodes) and each baseline's mean as a line. It writes the PNG and, beside it,
``validation.json`` (the curve and the baselines' returns per episode).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def interval95(values) -> tuple[float, float]:
    """``[low, high]`` of the mean's 95 % interval (the benchmark's Student's t; a point for one value)."""
    from ctgym.benchmark.report import interval

    mean, half = interval(values)
    return mean - (half or 0.0), mean + (half or 0.0)


def baseline_returns(env, seed: int, spec: str) -> list[float]:
    """The returns of policy ``spec`` on a run's validation episodes (``validation_env``), in order."""
    from ctgym.policies import build_policy

    env.restart()
    returns = []
    for k in range(len(env.names)):
        obs, info = env.reset()
        policy = build_policy(spec, config=env.unwrapped.config, seed=seed + k)
        policy.observe(info)  # a stopping rule (inverse-power:stop=EPS) reads the loop's figures
        total, done = 0.0, False
        while not done:
            action, _ = policy.predict(obs, deterministic=False)
            obs, reward, terminated, truncated, info = env.step(int(action))
            policy.observe(info)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a ctgym train output folder")
    parser.add_argument("--baselines", default="inverse-power,random", help="comma-separated policy specs")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (default: RUN/validation.png)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evals = args.run / "eval" / "evaluations.npz"
    if not evals.is_file():
        sys.exit(f"{evals} does not exist: the run has not validated yet (eval.freq > 0?)")
    data = np.load(evals)
    steps, results = data["timesteps"], data["results"]
    curve = [
        {"steps": int(s), "mean": float(r.mean()), "ci95": interval95(r)} for s, r in zip(steps, results, strict=True)
    ]
    from ctgym.agents.config import load_train_config
    from ctgym.agents.train import validation_env

    cfg = load_train_config(args.run / "train.yaml")
    env = validation_env(cfg)
    baselines = {spec: baseline_returns(env, cfg.seed, spec) for spec in args.baselines.split(",") if spec}
    env.close()

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(steps, [c["mean"] for c in curve], "o-", color="C0", label="agent (deterministic)")
    low, high = zip(*(c["ci95"] for c in curve), strict=True)
    ax.fill_between(steps, low, high, color="C0", alpha=0.2, label="agent 95 % interval")
    for i, (spec, rets) in enumerate(baselines.items()):
        ax.axhline(np.mean(rets), color=f"C{i + 1}", ls="--", label=f"{spec} (mean)")
    ax.set_xlabel("training steps")
    ax.set_ylabel(f"validation return ({results.shape[1]} episodes)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = args.out or args.run / "validation.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    figures = {
        "run": str(args.run),
        "curve": curve,
        "baselines": {
            k: {"returns": v, "mean": float(np.mean(v)), "ci95": interval95(v)} for k, v in baselines.items()
        },
    }
    out.with_name("validation.json").write_text(json.dumps(figures, indent=1, allow_nan=False) + "\n")
    if args.json:
        print(json.dumps(figures, allow_nan=False))
    else:
        print(f"{'policy':<24}{'mean return':>12}  95 % interval")
        for c in curve:
            print(f"{'agent @ ' + str(c['steps']):<24}{c['mean']:>12.4f}  [{c['ci95'][0]:.4f}, {c['ci95'][1]:.4f}]")
        for k, v in figures["baselines"].items():
            print(f"{k:<24}{v['mean']:>12.4f}  [{v['ci95'][0]:.4f}, {v['ci95'][1]:.4f}]")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
