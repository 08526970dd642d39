"""How far a trained agent's pose distribution is from uniform and from the paper's sampler.

On the states of the agent's own stochastic episodes (the states it meets in training), per
step: the entropy of the uniform draw over the valid pixels (random poses), of the inverse-power
sampler's distribution (the config's ``s``), and of the agent's masked distribution over the
pixels, in nats; the total-variation distance of the agent's distribution to each of the other
two; the stop action's probability; and the rank correlation of the agent's probabilities with
low scores (what the sampler prefers) and with near poses (the distance map, if observed).

    PYTHONPATH=$PWD python scripts/policy_entropy.py AGENT.zip --config fast \\
        --overrides-from configs/train/NAME.yaml --samples random:train:0-1 [--store DIR] [--json]

Prints a table (means over steps, each episode and all); ``--json`` the same as one document.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np


def _tv(p: np.ndarray, q: np.ndarray) -> float:
    return float(0.5 * np.abs(p - q).sum())


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (ties ranked by their mean; NaN where one side is constant)."""
    from scipy import stats

    if np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(stats.spearmanr(a, b).statistic)


def agent_probabilities(model, obs, mask: np.ndarray) -> np.ndarray:
    """The agent's ``(n_actions,)`` masked action probabilities at ``obs``."""
    import torch

    tensor, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        dist = model.policy.get_distribution(tensor, action_masks=mask[None])
    return dist.distribution.probs[0].cpu().numpy().astype(np.float64)


def episode_figures(env, model, s: float, sample: str, seed: int, rng: np.random.Generator) -> dict:
    """One stochastic episode of the agent on ``sample``; the per-step figures' means."""
    from scipy import stats

    from ctgym.sphere import inverse_power_probabilities

    obs, _ = env.reset(seed=seed, options={"sample": sample})
    rows, done = [], False
    while not done:
        mask = np.asarray(env.unwrapped.action_masks(), dtype=bool)
        npix = obs["score"].shape[0]
        valid = mask[:npix]
        p_agent = agent_probabilities(model, obs, mask)
        uniform = np.where(valid, 1.0 / valid.sum(), 0.0)
        score_known = obs["score_known"] > 0.5
        p_sampler = inverse_power_probabilities(np.where(score_known, obs["score"], np.nan), valid, s)
        stop = float(p_agent[npix:].sum())  # the stop action's probability, where the env has one
        pix = p_agent[:npix] / max(1e-300, 1.0 - stop)
        known = valid & score_known
        # what the agent prefers: low scores (as the sampler) and, with the distance map, near poses
        by_score = _rank_correlation(pix[known], -obs["score"][known]) if known.sum() > 2 else float("nan")
        near = _rank_correlation(pix[valid], -obs["distance"][valid]) if "distance" in obs else float("nan")
        rows.append(
            [
                math.log(valid.sum()),
                float(stats.entropy(p_sampler)),
                float(stats.entropy(pix)),
                _tv(pix, uniform),
                _tv(pix, p_sampler),
                stop,
                by_score,
                near,
            ]
        )
        action = int(rng.choice(len(p_agent), p=p_agent / p_agent.sum()))
        obs, _, term, trunc, _ = env.step(action)
        done = term or trunc
    names = [
        "uniform_entropy",
        "sampler_entropy",
        "agent_entropy",
        "tv_agent_uniform",
        "tv_agent_sampler",
        "p_stop",
        "rank_corr_low_score",
        "rank_corr_near",
    ]
    means = [float(np.nanmean(col)) if np.isfinite(col).any() else None for col in np.asarray(rows).T]
    return {"steps": len(rows), **dict(zip(names, means, strict=True))}


def main(argv=None) -> int:
    import gymnasium as gym
    import yaml
    from ctgym.agents.masked import algorithm_class, saved_algorithm

    import ctgym  # noqa: F401  (registers the env id)
    from ctgym.config import load_config
    from ctgym.samples import sample_names

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("agent", help="a ctgym train checkpoint or model .zip")
    ap.add_argument("--config", default="fast")
    ap.add_argument("--overrides-from", default=None, help="a training YAML whose env.overrides the env takes")
    ap.add_argument("--samples", default="random:train:0-1")
    ap.add_argument("--store", default=None, help="a measurement data set to read images from")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    overrides = {}
    if args.overrides_from:
        with open(args.overrides_from) as fh:
            overrides = yaml.safe_load(fh)["env"].get("overrides") or {}
    model = algorithm_class(saved_algorithm(args.agent)).load(args.agent, device="cpu")
    names = sample_names(args.samples)
    env = gym.make(
        "ctgym/RoboticCT-v0",
        config=args.config,
        sample=names[0],
        overrides=overrides or None,
        measurement_store=args.store,
    )
    s = load_config(args.config, overrides=overrides or None).sphere.s
    rng = np.random.default_rng(args.seed)
    episodes = []
    for k, name in enumerate(names):
        episodes.append({"sample": name, **episode_figures(env, model, s, name, args.seed + k, rng)})
    keys = [k for k in episodes[0] if k not in ("sample", "steps")]
    total = sum(e["steps"] for e in episodes)
    mean = {
        k: None if any(e[k] is None for e in episodes) else sum(e[k] * e["steps"] for e in episodes) / total
        for k in keys
    }
    doc = {"agent": args.agent, "config": args.config, "sampler_s": s, "episodes": episodes, "mean": mean}
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
        return 0
    print("| episode | steps | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 2) + "|")

    def cell(v):
        return "" if v is None else f"{v:.3f}"

    for e in episodes:
        print(f"| {e['sample']} | {e['steps']} | " + " | ".join(cell(e[k]) for k in keys) + " |")
    print(f"| all | {total} | " + " | ".join(cell(mean[k]) for k in keys) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
