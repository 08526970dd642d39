"""Hyperparameter studies on Ray Tune (``ctgym tune``): each trial one ``ctgym train`` run.

``tune(config, out)`` samples ``num_samples`` trial configs from the tune YAML's ``space``
(``ctgym.agents.tune_config``) over its base training YAML, trains each as ``ctgym train``
does, reports each validation (``validation_return``: the mean return of the validation
episodes, ``timesteps``: env steps) to Ray Tune, and lets ASHA stop the trials that fall behind.
Everything is checked before Ray starts (the YAML, Ray Tune installed, the output folder).
Output folder::

    tune.yaml            the validated study and its base training config (a rerun must match)
    runs/<trial id>/     each trial's ctgym train folder (train.yaml, eval/, checkpoints/, ...)
    ray/                 Ray Tune's experiment state (what a rerun restores)
    results.csv          one row per trial (written last but one, atomically)
    results.json         the same rows, the metric, and the best trial (by best validation return)

Rerunning the same study on ``out`` restores the Tuner: finished and stopped trials are kept,
unfinished (and errored) ones continue from their run's latest checkpoint. On a cluster ``out``
must be on a file system every node reaches (each trial writes its run folder itself).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import yaml
from ctgym.agents.config import TrainConfig, changed_keys, flat_keys
from ctgym.agents.train import latest_checkpoint, train, validation_figures, validation_history
from ctgym.agents.tune_config import TuneStudy, load_tune_config, trial_config

from ctgym.errors import ConfigError, CtGymError
from ctgym.outdir import check_out_dir, write_atomic

__all__ = ["RAY_INSTALL", "STATUSES", "results_columns", "tune"]

RAY_INSTALL = "pip install 'ctgym[ray]'"
STUDY_FILE = "tune.yaml"
RUNS = "runs"
EXPERIMENT = "ray"
STATUSES = ("finished", "stopped", "error", "unfinished")
"""A trial's status in the table: trained to ``total_timesteps``; stopped early by the scheduler;
failed (``error`` says why); not done yet (the study was interrupted: rerun it to continue)."""


def _require_ray_tune() -> None:
    try:
        import ray.tune  # noqa: F401
    except ImportError:
        raise CtGymError(f"ctgym tune needs Ray Tune, which is not installed; install it with {RAY_INSTALL}") from None


def _study_record(study: TuneStudy, base: TrainConfig) -> dict[str, Any]:
    """What ``tune.yaml`` holds: the study (its base as the training config it names) and the base."""
    return {"study": study.model_dump(mode="json"), "base": base.model_dump(mode="json")}


def _plan_out(out, record: dict[str, Any]) -> tuple[Path, str]:
    """``(out, plan)``, plan ``"create"`` (a new study) or ``"continue"`` (the study in ``out``),
    decided without writing anything.

    Raises:
        ConfigError: an unusable path, a folder that is not empty and holds no study, or one that
            holds another study (naming the keys it differs in).
    """
    out = check_out_dir(out)
    path = out / STUDY_FILE
    if not path.is_file():
        if out.exists() and any(out.iterdir()):
            raise ConfigError(
                f"--out {str(out)!r} is not empty and holds no ctgym tune study ({STUDY_FILE}); not using it"
            )
        return out, "create"
    try:
        old_flat = _flat_record(yaml.safe_load(path.read_text()))
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"--out {str(out)!r}: its {STUDY_FILE} does not read ({exc}); use another --out") from None
    changed = changed_keys(old_flat, _flat_record(record))
    if changed:
        shown = ", ".join(f"{k} ({a!r} -> {b!r})" for k, (a, b) in list(changed.items())[:8])
        more = f" and {len(changed) - 8} more" if len(changed) > 8 else ""
        raise ConfigError(
            f"--out {str(out)!r} holds a study of another tune YAML: it differs in {shown}{more}; rerun that study "
            "to continue it, or give this one another --out"
        )
    return out, "continue"


def _flat_record(record: dict[str, Any]) -> dict[str, Any]:
    """A ``tune.yaml`` record as flat keys, the base training config's under ``base.``; the
    study's own ``base`` (the name or path of that YAML) is left out: the config it names is compared."""
    flat = {**flat_keys(record["study"]), **{f"base.{k}": v for k, v in flat_keys(record["base"]).items()}}
    flat.pop("base", None)
    return flat


def _param_space(study: TuneStudy) -> dict[str, Any]:
    from ray import tune as ray_tune

    space = {}
    for key, dist in study.space.items():
        if dist.kind == "choice":
            space[key] = ray_tune.choice(list(dist.choice))
        else:
            space[key] = getattr(ray_tune, dist.kind)(*getattr(dist, dist.kind))
    return space


def _run_trial(params: dict[str, Any], *, base: dict, runs: str, cwd: str) -> None:
    """One trial (a Ray Tune function trainable): train ``base`` with ``params`` into
    ``runs/<trial id>``, reporting each validation; a run folder left by an interrupted study
    continues from its latest checkpoint, and a finished one only reports its last validation."""
    from ray import tune as ray_tune

    if os.path.isdir(cwd):  # relative paths of the base (env.config, measurement_store) are the driver's
        os.chdir(cwd)
    out = Path(runs) / ray_tune.get_context().get_trial_id()
    cfg = trial_config(TrainConfig.model_validate(base), params)

    final: list[dict] = []

    def report(figures: dict) -> None:
        # Tune stops a trial at a report (the scheduler's decision, or max_t reached) by ending its
        # process: the validation at total_timesteps is reported once the run is saved
        if figures["validation_return"] is None:
            return
        if figures["timesteps"] >= cfg.total_timesteps:
            final[:] = [figures]
        else:
            ray_tune.report(figures)

    if (out / "summary.json").is_file():
        timesteps, results, _ = validation_history(out)
        best, last = validation_figures(results)
        if timesteps:
            report({"timesteps": timesteps[-1], "validation_return": last, "best_validation_return": best})
    else:
        checkpoint = latest_checkpoint(out) if (out / "train.yaml").is_file() else None
        train(cfg, out, resume=checkpoint, force=checkpoint is None, progress=False, on_validation=report)
    if final:
        ray_tune.report(final[0])


def _trainable(study: TuneStudy, base: TrainConfig, out: Path):
    from ray import tune as ray_tune

    fn = ray_tune.with_parameters(
        _run_trial, base=base.model_dump(mode="json"), runs=str((out / RUNS).absolute()), cwd=os.getcwd()
    )
    return ray_tune.with_resources(fn, {"cpu": study.resources_per_trial.cpu, "gpu": study.resources_per_trial.gpu})


def _tuner(study: TuneStudy, base: TrainConfig, out: Path, verbose: int):
    """A new Tuner of ``study``, or the one whose state ``out/ray`` holds."""
    from ray import tune as ray_tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator

    trainable = _trainable(study, base, out)
    experiment = (out / EXPERIMENT).absolute()
    if ray_tune.Tuner.can_restore(str(experiment)):
        return ray_tune.Tuner.restore(str(experiment), trainable, resume_unfinished=True, resume_errored=True)
    scheduler = ASHAScheduler(
        time_attr="timesteps",
        max_t=study.max_t(base),
        grace_period=study.scheduler.grace_period,
        reduction_factor=study.scheduler.reduction_factor,
    )
    return ray_tune.Tuner(
        trainable,
        param_space=_param_space(study),
        tune_config=ray_tune.TuneConfig(
            metric=study.metric,
            mode=study.mode,
            num_samples=study.num_samples,
            scheduler=scheduler,
            search_alg=BasicVariantGenerator(random_state=study.seed),
        ),
        run_config=ray_tune.RunConfig(
            name=EXPERIMENT,
            storage_path=str(out.absolute()),
            verbose=verbose,
            failure_config=ray_tune.FailureConfig(max_failures=0),
        ),
    )


def results_columns(study: TuneStudy) -> list[str]:
    """The columns of ``results.csv``: the trial, its status, its sampled values, its figures, its folder."""
    return [
        "trial",
        "status",
        *study.space,
        "steps",
        "best_validation_return",
        "last_validation_return",
        "run_folder",
        "error",
    ]


def _row(trial, study: TuneStudy, out: Path) -> dict[str, Any]:
    """One trial's row: its run folder's validations (every one, a resumed run's earlier ones too)."""
    folder = out / RUNS / trial.trial_id
    timesteps, results, _ = validation_history(folder) if (folder / "eval").is_dir() else ([], [], [])
    best, last = validation_figures(results)
    summary_path = folder / "summary.json"
    steps = json.loads(summary_path.read_text())["num_timesteps"] if summary_path.is_file() else None
    error = trial.get_error() if trial.status == "ERROR" else None
    if summary_path.is_file():
        status = "finished"
    elif error is not None or trial.status == "ERROR":
        status = "error"
    elif trial.status == "TERMINATED":
        status = "stopped"
    else:
        status = "unfinished"
    return {
        "trial": trial.trial_id,
        "status": status,
        **{key: _plain(trial.config.get(key)) for key in study.space},
        "steps": steps if steps is not None else (timesteps[-1] if timesteps else 0),
        "best_validation_return": best,
        "last_validation_return": last,
        "run_folder": f"{RUNS}/{trial.trial_id}",
        "error": _last_line(error) if error else None,
    }


def _plain(value):
    value = value.item() if hasattr(value, "item") else value
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _last_line(text: str) -> str:
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return lines[-1] if lines else str(text)


def _write_results(out: Path, study: TuneStudy, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Write ``results.csv`` and ``results.json``; return the latter's document."""
    columns = results_columns(study)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(
            {k: "" if v is None else json.dumps(v) if isinstance(v, list | dict) else v for k, v in row.items()}
        )
    write_atomic(out / "results.csv", buf.getvalue())
    ranked = [r for r in rows if r["best_validation_return"] is not None]
    best = max(ranked, key=lambda r: r["best_validation_return"])["trial"] if ranked else None
    document = {"metric": study.metric, "mode": study.mode, "best_trial": best, "trials": rows}
    write_atomic(out / "results.json", json.dumps(document, indent=2, allow_nan=False))
    return document


def tune(
    config: str | Path | TuneStudy | dict,
    out: str | Path,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    verbose: int = 1,
) -> dict[str, Any]:
    """Run (or continue) the study ``config`` into ``out`` (see the module docstring).

    Args:
        config: a tune YAML (built-in name or path), a mapping or a ``TuneStudy``.
        out: the study's folder; rerun on it to continue.
        address: an existing Ray cluster's address (``ray.init(address=...)``); None starts a
            local instance with ``num_cpus`` CPUs (None: the CPUs this process may use). An
            initialised Ray is used as it is.
        verbose: Ray Tune's progress output, 0 (none) to 3.

    Returns:
        ``results.json``'s document: ``{"metric", "mode", "best_trial", "trials": [rows]}``.

    Raises:
        CtGymError: Ray Tune is not installed.
        ConfigError: a bad tune YAML, an unusable ``out``, one that holds another study, or an
            ``address`` where no Ray head answers; all before Ray starts and ``out`` is touched.
    """
    from ctgym.benchmark.executors import check_ray_address, init_ray

    _require_ray_tune()
    study = load_tune_config(config)
    base = study.base_config()
    record = _study_record(study, base)
    out, plan = _plan_out(out, record)
    check_ray_address(address)
    if plan == "create":
        write_atomic(out / STUDY_FILE, yaml.safe_dump(record, sort_keys=False))
    from ray.tune import ExperimentAnalysis

    started = init_ray(address, num_cpus)
    try:
        results = _tuner(study, base, out, verbose).fit()
        trials = sorted(ExperimentAnalysis(results.experiment_path).trials, key=lambda t: t.trial_id)
        rows = [_row(trial, study, out) for trial in trials]
    finally:
        if started:
            import ray

            ray.shutdown()
    return _write_results(out, study, rows)
