"""One benchmark episode: a (policy, sample, seed) task played through the environment.

``run_task`` is what every executor runs (in this process, a worker process or a Ray task):
it returns the episode's record (JSON-able, every float finite or ``None``) and its final
reconstruction; the driver writes both. Environments are kept per process and reused across
episodes of the same config and sample (their measurement caches change speed, never results).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["TOUR", "EpisodeTask", "run_task"]

TOUR = "tour"
"""``EpisodeTask.budget`` of a whole-sphere run that plays its whole tour (``--budget whole-sphere``)."""

_ENVS: dict = {}


@dataclass(frozen=True)
class EpisodeTask:
    """One episode: the canonical policy spec, the sample name, the seed, the budget (images,
    scout included, or ``TOUR``), the config (name or path) and extra dotted overrides."""

    policy: str
    sample: str
    seed: int
    budget: int | str
    config: str
    overrides: tuple = ()  # ((dotted key, value), ...), besides the policy's and the budget's

    def as_dict(self) -> dict:
        return asdict(self)


def _env(config, sample: str):
    from ctgym.envs.robotic_ct_v0 import RoboticCTEnv

    key = (config.model_dump_json(), sample)
    env = _ENVS.get(key)
    if env is None:
        if len(_ENVS) >= 8:
            _ENVS.clear()
        env = _ENVS[key] = RoboticCTEnv(config=config, sample=sample)
    return env


def _finite(value):
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def run_task(task: EpisodeTask | dict) -> tuple[dict, np.ndarray]:
    """Play one episode; ``(record, volume)`` with ``volume`` the final reconstruction, float32 ``(nz, ny, nx)``.

    The episode runs on one torch thread (benchmarks run episodes side by side), so its figures
    are the same whichever executor and however many workers run it.
    """
    import torch

    if isinstance(task, dict):
        task = EpisodeTask(**{**task, "overrides": tuple(tuple(kv) for kv in task.get("overrides", ()))})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _play(task)
    finally:
        torch.set_num_threads(threads)


def _play(task: EpisodeTask) -> tuple[dict, np.ndarray]:
    from ctgym.config import load_config
    from ctgym.policies import build_policy, describe_policy, parse_policy
    from ctgym.sphere import Outcome

    t0 = time.perf_counter()
    spec = parse_policy(task.policy)
    tour = task.budget == TOUR
    overrides = {**dict(task.overrides), **spec.overrides()}
    base = load_config(task.config, overrides)
    if tour:  # room for the whole tour: it ends when the tour does
        room = 12 * base.sphere.loop_nside**2 + 12 * base.sphere.scout_nside**2
        overrides.update({"acquisition.budget": room, "env.max_episode_steps": room})
    else:
        overrides["acquisition.budget"] = int(task.budget)
    config = load_config(task.config, overrides)
    env = _env(config, task.sample)
    policy = build_policy(spec, config=config, seed=task.seed, budget=0 if tour else None)
    obs, info = env.reset(seed=task.seed)
    policy.observe(info)
    session = env.session
    done = policy.tour_left(obs) == 0 if tour else session.n_acquired >= config.acquisition.budget
    episode_return = 0.0  # the env's reward (the config's env section), summed: what an agent is trained on
    stopped = False
    while not done:
        action, _ = policy.predict(obs, deterministic=spec.deterministic)
        obs, reward, terminated, truncated, info = env.step(int(action))
        policy.observe(info)
        stopped = info["stopped"]
        episode_return += float(reward)
        done = terminated or truncated or (tour and policy.tour_left(obs) == 0)
    loop_s = time.perf_counter() - t0
    evaluation = session.evaluate_final(with_ssim=True)
    compute_s = time.perf_counter() - t0

    metrics, missing = {}, dict(evaluation.metrics.get("missing") or {})
    for name, value in evaluation.metrics.items():
        if name == "missing":
            continue
        metrics[name] = _finite(value)
        if metrics[name] is None and name not in missing:
            missing[name] = "not finite" if value is not None else "not computed"
    records = session.records
    count = {o: sum(1 for r in records if r.outcome == o) for o in Outcome}
    dense = session.dense
    record = {
        "task": task.as_dict(),
        "policy": spec.text,
        "sample": task.sample,
        "seed": task.seed,
        "budget": session.n_acquired if tour else int(task.budget),
        "n_acquired": session.n_acquired,
        "stopped": bool(stopped),  # the policy played the stop action, before the budget
        "n_attempted": len(records),
        "n_scout": sum(1 for r in records if r.phase == "scout" and r.outcome == Outcome.ACQUIRED),
        "failures_unreachable": count[Outcome.UNREACHABLE],
        "failures_hardware": count[Outcome.HARDWARE_FAILURE],
        "failures_calibration": count[Outcome.CALIBRATION_FAILURE],
        "measurement_time_s": float(session.measurement_time_s),
        "move_time_s": float(sum(r.move_s for r in records)),
        "episode_return": episode_return,
        "compute_time_s": compute_s,
        "loop_time_s": loop_s,
        "metrics": metrics,
        "metrics_missing": missing,
        "played": describe_policy(policy, spec),
        "config": config.name,
        "trajectory": {
            "nside": dense.nside,
            "scout": [int(r.dense_pixel) for r in records if r.phase == "scout" and r.outcome == Outcome.ACQUIRED],
            "loop": [int(r.pixel) for r in records if r.phase == "loop" and r.outcome == Outcome.ACQUIRED],
            "failed": [int(r.dense_pixel) for r in records if r.outcome != Outcome.ACQUIRED],
            "unreachable": np.flatnonzero(dense.unreachable).astype(int).tolist(),
        },
    }
    volume = evaluation.volume.detach().cpu().numpy().astype(np.float32)
    return record, volume
