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
    scout included, or ``TOUR``), the config (name or path), extra dotted overrides and the
    budget curve (the image counts, ascending, at which the final figures are also computed)."""

    policy: str
    sample: str
    seed: int
    budget: int | str
    config: str
    overrides: tuple = ()  # ((dotted key, value), ...), besides the policy's and the budget's
    curve: tuple = ()

    def as_dict(self) -> dict:
        """The task as a JSON-able dict; an empty ``curve`` is left out, so the tasks (and the
        episode files) of benchmarks without a budget curve keep their keys."""
        out = asdict(self)
        if not self.curve:
            del out["curve"]
        return out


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
        task = EpisodeTask(
            **{
                **task,
                "overrides": tuple(tuple(kv) for kv in task.get("overrides", ())),
                "curve": tuple(task.get("curve", ())),
            }
        )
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
    metrics, missing = {}, {}
    _add_figures(metrics, missing, evaluation.metrics)
    names = list(metrics)
    for n in task.curve:
        _add_curve_figures(metrics, missing, session, int(n), names)
    compute_s = time.perf_counter() - t0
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
        "anytime": anytime_curve(session.updates, config.env.update_every),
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


def _add_figures(metrics: dict, missing: dict, figures: dict, suffix: str = "") -> None:
    """Put the final ``figures`` (``evaluate_final``'s metrics) into ``metrics`` as finite floats
    or ``None``, each name with ``suffix``, and the reason of each ``None`` into ``missing``."""
    missing.update({name + suffix: why for name, why in (figures.get("missing") or {}).items()})
    for name, value in figures.items():
        if name == "missing":
            continue
        key = name + suffix
        metrics[key] = _finite(value)
        if metrics[key] is None and key not in missing:
            missing[key] = "not finite" if value is not None else "not computed"


def _add_curve_figures(metrics: dict, missing: dict, session, n: int, names: list[str]) -> None:
    """The final figures of the episode's first ``n`` images (scout included) as ``<name>@<n>``;
    ``None`` each, with the reason, where the episode acquired fewer (it stopped or ran out of poses)."""
    if n > session.n_acquired:
        for name in names:
            metrics[f"{name}@{n}"] = None
            missing[f"{name}@{n}"] = f"the episode acquired {session.n_acquired} images, fewer than {n}"
        return
    _add_figures(metrics, missing, session.evaluate_final(with_ssim=True, n_images=n).metrics, f"@{n}")


def anytime_curve(updates, update_every: int) -> dict:
    """The episode's anytime curve from its loop updates (``AcquisitionSession.updates``): per
    update, the images it holds (scout included), the measurement time when its last image was
    acquired (s) and its loop ``quality_ref`` (``None`` where not finite); ``update_every`` is the
    config's ``env.update_every`` (with K > 1 there is one entry per K acquisitions, not per image)."""
    return {
        "images": [int(u.n_images) for u in updates],
        "time_s": [float(u.time_s) for u in updates],
        "quality_ref": [_finite(u.figures.get("quality_ref")) for u in updates],
        "update_every": int(update_every),
    }
