"""``run_benchmark``: every (policy, sample, seed) episode once, on equal terms, resumable."""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path

from ctgym.benchmark.episode import TOUR, EpisodeTask
from ctgym.benchmark.executors import check_ray_address, execute
from ctgym.benchmark.store import (
    DamagedEpisode,
    check_manifest,
    episode_paths,
    read_episode,
    write_csv,
    write_episode,
)
from ctgym.errors import ConfigError, SampleError
from ctgym.outdir import check_out_dir
from ctgym.process import sigterm_as_exit

__all__ = [
    "MAX_SAMPLES",
    "WHOLE_SPHERE_BUDGET",
    "expand_samples",
    "metric_names",
    "parse_budget_curve",
    "parse_sweep",
    "plan",
    "run_benchmark",
]

WHOLE_SPHERE_BUDGET = "whole-sphere"
"""``budget`` value giving every policy the images the whole-sphere tour acquires (per sample and seed)."""

SWEEP_KEYS = ("r", "s")


def metric_names(records: Sequence[dict] = ()) -> tuple[str, ...]:
    """The metric names: ``ctgym.metrics.REFERENCE_METRIC_NAMES`` (the headline ``quality_ref``
    first), then ``METRIC_NAMES`` (against the truth), then any other a record holds."""
    from ctgym import metrics

    names = [*metrics.REFERENCE_METRIC_NAMES, *metrics.METRIC_NAMES]
    for record in records:
        names += [k for k in record["metrics"] if k not in names]
    return tuple(names)


def parse_sweep(items: Sequence[str]) -> dict[str, list[float]]:
    """``["r=5,10,15", "s=5,10,20"]`` -> ``{"r": [5, 10, 15], "s": [5, 10, 20]}`` (both keys required,
    each value in the range of the inverse-power spec's parameter)."""
    from ctgym.policies import parameter_range

    out: dict[str, list[float]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or key not in SWEEP_KEYS or key in out:
            raise ConfigError(f"--sweep takes r=LIST s=LIST (e.g. r=5,10,15 s=5,10,20), got {item!r}")
        try:
            out[key] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"--sweep {item!r}: values must be numbers separated by commas") from None
        if not out[key]:
            raise ConfigError(f"--sweep {item!r}: no values")
        param = parameter_range("inverse-power", key)
        bad = [v for v in out[key] if not param.contains(v)]
        if bad:
            raise ConfigError(f"--sweep {item!r}: {key} must be {param.allowed()}, got {bad[0]:g}")
    if set(out) != set(SWEEP_KEYS):
        raise ConfigError(f"--sweep needs both r=LIST and s=LIST, got {' '.join(items)!r}")
    return out


def parse_budget_curve(text: str) -> list[int]:
    """``"60,90,120"`` -> ``[60, 90, 120]`` (checked against the budget by ``run_benchmark``)."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ConfigError(f"--budget-curve takes image counts separated by commas (e.g. 60,90,120), got {text!r}")
    try:
        return [int(t) for t in items]
    except ValueError:
        raise ConfigError(
            f"--budget-curve {text!r}: values must be whole numbers of images separated by commas (e.g. 60,90,120)"
        ) from None


def _check_budget_curve(curve, budget, cfg) -> list[int]:
    """The budget curve as ints: each a positive image count, ascending without repeats, at most
    the budget (``"whole-sphere"``: known only per episode, so not bounded here)."""
    values = list(curve)
    if not values:
        raise ConfigError("budget curve: no values; give image counts such as 60,90,120 (or leave it out)")
    bad = [v for v in values if isinstance(v, bool) or not isinstance(v, int) or v < 1]
    if bad:
        raise ConfigError(f"budget curve: every value must be a positive whole number of images, got {bad[0]!r}")
    if any(b <= a for a, b in itertools.pairwise(values)):
        raise ConfigError(f"budget curve: values must be ascending without repeats, got {','.join(map(str, values))}")
    limit = cfg.acquisition.budget if budget is None else budget
    if limit != WHOLE_SPHERE_BUDGET and values[-1] > limit:
        raise ConfigError(
            f"budget curve: {values[-1]} images is over the budget of {limit} images (scout included); "
            f"allowed: 1 to {limit}"
        )
    return values


def sweep_policies(sweep: dict[str, list[float]]) -> list[str]:
    """The inverse-power specs of a sweep, ``r`` slowest."""
    from ctgym.policies import parse_policy

    return [parse_policy(f"inverse-power:r={r!r}:s={s!r}").text for r in sweep["r"] for s in sweep["s"]]


MAX_SAMPLES = 1000
"""The most samples one benchmark takes, sets expanded (``random:train`` alone has 100,000)."""


def expand_samples(samples: Sequence[str]) -> list[str]:
    """The sample names with each set (``random:test``, ``random:test:0-19``) replaced by its
    members, ``random:<split>:<i>`` in order (``ctgym.samples.sample_names``).

    Raises:
        SampleError: a malformed set, or more than ``MAX_SAMPLES`` samples in all.
    """
    from ctgym.samples import is_sample_set, sample_names

    out = []
    for s in samples:
        out += sample_names(s, by_member=True) if is_sample_set(s) else [s]
        if len(out) > MAX_SAMPLES:
            raise SampleError(
                f"the benchmark's samples come to more than {MAX_SAMPLES} with {s!r}; name a member range "
                "such as 'random:test:0-19'"
            )
    return out


def _validate(config, policies, samples, seeds, budget, metrics, curve=None):
    """Everything a benchmark is given, checked before anything is written: ``(cfg, specs,
    config hash, agents, curve)``, ``agents`` the identity of each trained agent's model file by
    spec, ``curve`` the budget curve as a list (``[]`` without one)."""
    from ctgym.config import config_hash, load_config
    from ctgym.policies import check_policy, parse_policy, policy_names
    from ctgym.samples import get_sample, list_samples

    cfg = load_config(config)
    specs = [parse_policy(p).text for p in policies]
    if not specs:
        raise ConfigError(f"no policies given; allowed: {', '.join(policy_names())}")
    if len(set(specs)) != len(specs):
        raise ConfigError(f"a policy is named twice in {', '.join(specs)}")
    if not samples:
        raise ConfigError(f"no samples given; built-in: {', '.join(list_samples())}")
    if len(set(samples)) != len(samples):
        raise ConfigError(f"a sample is named twice in {', '.join(samples)}")
    for s in samples:
        get_sample(s)  # SampleError lists the allowed names
    if isinstance(seeds, bool) or int(seeds) != seeds or seeds < 1:
        raise ConfigError(f"seeds must be a positive integer (episodes per policy and sample), got {seeds!r}")
    if budget is not None and budget != WHOLE_SPHERE_BUDGET:
        if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
            raise ConfigError(f"budget must be a positive integer or {WHOLE_SPHERE_BUDGET!r}, got {budget!r}")
    curve = [] if curve is None else _check_budget_curve(curve, budget, cfg)
    if metrics is not None and not metrics:
        raise ConfigError(f"no metrics given; allowed: {', '.join(metric_names())} (or leave --metrics out: all)")
    if metrics:
        known = metric_names()
        known = [*known, *(f"{m}@{n}" for n in curve for m in known)]
        bad = [m for m in metrics if known and m not in known]
        if bad:
            raise ConfigError(f"unknown metric(s) {', '.join(bad)}; allowed: {', '.join(known)}")
    agents = {}
    for spec in specs:
        identity = check_policy(spec, cfg)
        if identity:
            agents[spec] = identity
    return cfg, specs, config_hash(cfg), agents, curve


def plan(
    config: str, specs: Sequence[str], samples: Sequence[str], seeds: int, budget, cfg, curve: Sequence[int] = ()
) -> list[EpisodeTask]:
    """The episodes of a benchmark with an integer or the config's budget (``budget`` ``None``)."""
    n = cfg.acquisition.budget if budget is None else budget
    curve = tuple(curve)
    return [EpisodeTask(p, s, k, n, str(config), curve=curve) for p in specs for s in samples for k in range(seeds)]


def _tour_spec(specs: Sequence[str]) -> str:
    from ctgym.policies import parse_policy

    for p in specs:
        if parse_policy(p).name == "whole-sphere":
            return p
    return "whole-sphere"


def run_benchmark(
    *,
    config: str = "fast",
    policies: Sequence[str] = ("inverse-power", "whole-sphere", "random"),
    samples: Sequence[str] = ("paper-1",),
    seeds: int = 1,
    out_dir: str | Path = "runs/benchmark",
    budget: int | str | None = None,
    sweep: dict[str, list[float]] | None = None,
    metrics: Sequence[str] | None = None,
    budget_curve: Sequence[int] | None = None,
    workers: int | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict:
    """Run (or resume) a benchmark into ``out_dir``; write ``results.csv``, ``report.md`` and figures.

    Args:
        config: config name or YAML path.
        policies: policy specs (``ctgym.policies``); replaced by the sweep's when ``sweep`` is given.
        samples: sample names; a set (``random:test:0-19``) stands for its members (:func:`expand_samples`).
        seeds: episodes per (policy, sample), seeds ``0 .. seeds - 1``.
        budget: images per episode, scout included: an int, ``"whole-sphere"`` (what the
            whole-sphere tour acquires on that sample with that seed) or ``None`` (the config's).
        sweep: ``{"r": [...], "s": [...]}``: the inverse-power hyperparameter grid.
        metrics: the metrics the report's tables show (default: all, and the ``*_ref`` ones at
            each budget of the curve).
        budget_curve: image counts (scout included, ascending, at most the budget): each episode
            also reports the final figures of its first N images as ``<metric>@<N>``.
        workers, executor, ray_address: see ``ctgym.benchmark.executors.execute``.

    Everything is checked before anything is written (the output folder, every argument, each
    policy built once, an agent file's model against the config's spaces); SIGTERM stops the run
    as Ctrl-C does. A rerun resumes: finished episodes are kept, damaged ones run again.

    Returns:
        ``{"episodes": total, "ran": newly run, "skipped": already finished, "rerun": the damaged
        episode files run again, "wall_s": seconds}``.

    Raises:
        ConfigError, SampleError: a bad argument or output folder, or a folder holding another
            benchmark (or a changed agent file), before any episode runs.
    """
    t0 = time.perf_counter()
    out_dir = check_out_dir(out_dir)
    if ray_address is not None and executor != "ray":
        raise ConfigError(f"--ray-address {ray_address!r} is for --executor ray; this run's executor is {executor!r}")
    if executor == "ray":
        check_ray_address(ray_address)
    if sweep is not None:
        policies = sweep_policies(sweep)
    samples = expand_samples(samples)
    cfg, specs, chash, agents, curve = _validate(config, list(policies), samples, seeds, budget, metrics, budget_curve)
    manifest = {
        "config": str(config),
        "config_hash": chash,
        "policies": specs,
        "samples": list(samples),
        "seeds": int(seeds),
        "budget": budget,
        "sweep": sweep,
    }
    if agents:  # only then: folders of benchmarks without agents keep their manifest
        manifest["agents"] = agents
    if curve:  # as the agents: a folder without a curve keeps its manifest
        manifest["budget_curve"] = curve
    with sigterm_as_exit():  # as Ctrl-C: the workers are stopped, finished episodes kept
        check_manifest(out_dir, manifest)
        if cfg.robot.pose_table:  # the arm's pose table, read or built once here rather than in every worker
            from ctgym.dataset_build import store_pose_table

            store_pose_table(cfg)
        return _run(out_dir, manifest, cfg, budget, metrics, workers, executor, ray_address, progress, t0)


def _run(out_dir, manifest, cfg, budget, metrics, workers, executor, ray_address, progress, t0) -> dict:
    config, specs, samples, seeds = manifest["config"], manifest["policies"], manifest["samples"], manifest["seeds"]
    agents = manifest.get("agents", {})
    curve = tuple(manifest.get("budget_curve", ()))
    bar = _bar(progress)
    ran = skipped = 0
    rerun: list[str] = []

    def run(tasks):
        nonlocal ran, skipped
        out = {}
        todo = []
        for task in tasks:
            record = _finished(out_dir, task, agents, rerun)
            if record is None:
                todo.append(task)
            else:
                out[task] = record
                skipped += 1
        if bar is not None:
            bar.total = (bar.total or 0) + len(tasks)
            bar.update(len(tasks) - len(todo))
        # a sample's episodes back to back: a worker keeps an env per sample, whose cache then
        # replays the sample's scout scan for every policy after the first (same figures, less time)
        todo.sort(key=lambda t: (t.sample, t.config))
        with closing(execute(todo, executor=executor, workers=workers, address=ray_address)) as results:
            for task, record, volume in results:
                _check_played(task, record, agents)
                write_episode(out_dir, task, record, volume)
                out[task] = record
                ran += 1
                if bar is not None:
                    bar.update(1)
        return out

    records: dict[EpisodeTask, dict] = {}
    if budget == WHOLE_SPHERE_BUDGET:
        tour = _tour_spec(specs)
        tours = run([EpisodeTask(tour, s, k, TOUR, str(config), curve=curve) for s in samples for k in range(seeds)])
        records.update(tours)
        budgets = {(t.sample, t.seed): r["n_acquired"] for t, r in tours.items()}
        rest = [
            EpisodeTask(p, s, k, budgets[(s, k)], str(config), curve=curve)
            for p in specs
            if p != tour
            for s in samples
            for k in range(seeds)
        ]
        records.update(run(rest))
    else:
        records.update(run(plan(config, specs, samples, seeds, budget, cfg, curve)))
    if bar is not None:
        bar.close()

    order = {p: i for i, p in enumerate(specs)}
    sample_order = {s: i for i, s in enumerate(samples)}
    rows = sorted(
        (r for r in records.values() if r["policy"] in order),
        key=lambda r: (order[r["policy"]], sample_order[r["sample"]], r["seed"]),
    )
    names = metric_names(rows)
    write_csv(out_dir / "results.csv", rows, names)
    from ctgym.benchmark.report import write_report

    tasks_by_record = {id(r): t for t, r in records.items()}
    write_report(
        out_dir,
        rows,
        [tasks_by_record[id(r)] for r in rows],
        manifest,
        list(metrics) if metrics else _report_metrics(names),
    )
    return {
        "episodes": len(rows),
        "ran": ran,
        "skipped": skipped,
        "rerun": rerun,
        "wall_s": time.perf_counter() - t0,
    }


def _report_metrics(names: Sequence[str]) -> list[str]:
    """The report's default rows: every figure at the full budget, and at each budget of the curve
    (``<metric>@<N>``) those against the reference (``*_ref``); the CSV has every figure at each."""
    from ctgym.metrics import REFERENCE_METRIC_NAMES

    return [n for n in names if "@" not in n or n.partition("@")[0] in REFERENCE_METRIC_NAMES]


def _played_agent(record: dict) -> dict:
    from ctgym.policies import AGENT_IDENTITY

    params = record.get("played", {}).get("params", {})
    return {k: params.get(k) for k in AGENT_IDENTITY}


def _finished(out_dir: Path, task: EpisodeTask, agents: dict, rerun: list[str]) -> dict | None:
    """A finished episode's record, or ``None`` (to be run); a damaged episode, or one another
    agent file played, is to be run again, and said so on stderr (its file appended to ``rerun``)."""
    try:
        record = read_episode(out_dir, task)
    except DamagedEpisode as exc:
        rerun.append(str(exc.path))
        print(f"ctgym: {exc.path} is damaged ({exc.why}); running that episode again", file=sys.stderr)
        return None
    if record is not None and task.policy in agents and _played_agent(record) != agents[task.policy]:
        path = episode_paths(out_dir, task)[0]
        path.unlink()
        rerun.append(str(path))
        print(f"ctgym: {path} was played by another agent file; running that episode again", file=sys.stderr)
        return None
    return record


def _check_played(task: EpisodeTask, record: dict, agents: dict) -> None:
    """Refuse an episode that another model file played than the one the benchmark started with."""
    expected = agents.get(task.policy)
    if expected is not None and _played_agent(record) != expected:
        raise ConfigError(
            f"agent file {task.policy.partition(':')[2]!r} changed while the benchmark ran (sha256 "
            f"{expected['sha256'][:12]} at the start, {str(_played_agent(record)['sha256'])[:12]} in an episode); "
            "put the first file back and rerun to resume"
        )


def _bar(enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=0, unit="episode", desc="benchmark")
