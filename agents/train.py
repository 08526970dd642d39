"""Training SB3 agents on ``ctgym/RoboticCT-v0`` from a ``TrainConfig`` (``ctgym train``).

``train(config, out)`` builds the vectorised training envs (``env.train_samples``, env ``i``
seeded ``seed + i``), the algorithm (``MaskablePPO`` by default, ``PPO`` or ``DQN`` for
comparison) with the sphere-convolution features extractor, and learns, with:

* validation: ``MaskableEvalCallback`` every ``eval.freq`` steps on the same
  ``eval.episodes`` validation samples (member ``k`` of ``env.val_samples`` with seed
  ``seed + k``), deterministic and masked for every algorithm; the best model is kept;
* checkpoints every ``checkpoint.freq`` steps; ``resume=CHECKPOINT`` (a checkpoint of a run,
  inside its folder) continues the step count (``reset_num_timesteps=False``) up to
  ``total_timesteps``. The config may differ from the run's ``train.yaml`` only in the keys of
  ``RESUMABLE`` (applied to the model, and written to ``train.yaml``); the run's earlier
  validations are kept, so ``best/`` and the summary's best are over all of them;
* TensorBoard logs and a progress bar;
* SIGTERM or SIGINT (a scheduler's pre-emption, Ctrl-C) ends learning at the next env step,
  drops a validation under way, saves ``checkpoints/model_<steps>_steps.zip`` and raises
  ``TrainingStopped`` (``ctgym train`` exits 143 or 130); ``resume`` continues from it. A second
  signal ends at once. Subprocess workers ignore both signals and end with the main process.

Everything is checked before the output folder is touched (the config, the device on this
machine, the output path, ``env.measurement_store``, a checkpoint's algorithm, spaces and
config), so a run that cannot start leaves it as it was. Output folder (refused when it exists,
unless ``force``, or ``resume`` into it)::

    train.yaml            the validated config
    checkpoints/          model_<steps>_steps.zip
    eval/evaluations.npz  validation returns per evaluation (timesteps, results, ep_lengths)
    best/best_model.zip   the best validated model
    tb/                   TensorBoard logs
    model.zip             the final model (written last but one, atomically)
    summary.json          steps, wall time, validation figures: the run finished
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from ctgym.agents.config import TrainConfig, changed_keys, flat_keys, load_train_config
from ctgym.agents.features import SphereConvExtractor
from ctgym.agents.masked import MaskedModelProxy, algorithm_class, saved_algorithm
from ctgym.agents.pixel_head import MaskablePixelPolicy, PixelPolicy, SpherePixelExtractor

from ctgym.config import check_device
from ctgym.dataset import check_store
from ctgym.errors import ConfigError, CtGymError
from ctgym.outdir import check_out_dir, write_atomic
from ctgym.process import StopRequest, exit_with_parent, ignore_stop_signals, stop_on_signal

__all__ = [
    "RESUMABLE",
    "FixedSamples",
    "TrainingStopped",
    "latest_checkpoint",
    "make_env_fn",
    "make_vec_env",
    "resume_changes",
    "train",
    "validation_env",
    "validation_figures",
    "validation_history",
]


def make_env_fn(
    config="fast",
    sample="random",
    seed: int = 0,
    torch_threads: int | None = None,
    *,
    subprocess_worker: bool = False,
    **env_kwargs: Any,
) -> Callable[[], gym.Env]:
    """A picklable factory of one ``ctgym/RoboticCT-v0`` (for ``SubprocVecEnv``).

    ``seed`` seeds the env's action space; its episodes are seeded by the first ``reset``
    (``make_vec_env`` gives env ``i`` the seed ``seed + i``). ``torch_threads``: set the torch
    CPU threads of the process that builds the env (a subprocess worker); None leaves them.
    ``subprocess_worker``: the factory runs in a worker process of ``SubprocVecEnv``, which then
    ignores SIGTERM and SIGINT (its parent ends the step in hand and closes it, see ``train``)
    and ends with its parent.
    """

    def _make() -> gym.Env:
        import ctgym  # noqa: F401  (registers the id in the subprocess)

        if subprocess_worker:
            ignore_stop_signals()
            exit_with_parent(os.getppid())
        if torch_threads is not None:
            import torch

            torch.set_num_threads(torch_threads)

        env = gym.make("ctgym/RoboticCT-v0", config=config, sample=sample, **env_kwargs)
        env.action_space.seed(seed)
        return env

    return _make


def make_vec_env(
    n_envs: int = 1,
    *,
    subprocess: bool = False,
    config="fast",
    sample="random",
    seed: int = 0,
    torch_threads: int | None = None,
    **env_kwargs: Any,
):
    """``n_envs`` environments whose first resets are seeded ``seed, seed+1, ...``, in a Dummy- or SubprocVecEnv.

    Subprocess workers share the machine's cores: each gets ``torch_threads`` torch threads,
    by default ``cores // n_envs`` (at least 1), since every worker starting a thread per core
    oversubscribes the machine and runs several times slower.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if subprocess and torch_threads is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        torch_threads = max(1, cores // n_envs)
    fns = [
        make_env_fn(
            config, sample, seed + i, torch_threads if subprocess else None, subprocess_worker=subprocess, **env_kwargs
        )
        for i in range(n_envs)
    ]
    vec = SubprocVecEnv(fns, start_method="spawn") if subprocess else DummyVecEnv(fns)
    vec.seed(seed)
    return vec


class FixedSamples(gym.Wrapper):
    """Reset ``k`` (counted from ``restart()``) mounts ``names[k % len(names)]`` with seed ``seed + k``.

    Every validation then sees the same episodes, so its figures are comparable over training.
    """

    def __init__(self, env: gym.Env, names: Sequence[str], seed: int = 0):
        super().__init__(env)
        self.names = list(names)
        self.base_seed = int(seed)
        self._k = 0

    def restart(self) -> None:
        self._k = 0

    def reset(self, *, seed=None, options=None):
        k = self._k
        self._k += 1
        return self.env.reset(seed=self.base_seed + k, options={"sample": self.names[k % len(self.names)]})


def validation_env(cfg: TrainConfig) -> FixedSamples:
    """The env of a run's validation: its first ``eval.episodes`` validation samples in order,
    episode ``k`` seeded ``seed + k`` (call ``restart()`` before each validation), with
    ``eval.overrides`` (the reward it is scored by) on top of the training env's config."""
    from ctgym.samples import sample_names

    names = sample_names(cfg.env.val_samples)[: cfg.eval.episodes]
    # options of the env are resolved in the worker, so the val env uses the first name as its
    # default; the store is a cache of simulated images: reading it changes no figure, and spares
    # each validation the scout scans of its samples
    env_fn = make_env_fn(
        cfg.env.config,
        names[0],
        cfg.seed,
        overrides=cfg.validation_overrides() or None,
        measurement_store=cfg.env.measurement_store,
    )
    return FixedSamples(env_fn(), names, seed=cfg.seed)


def validation_figures(results: Sequence[Sequence[float]]) -> tuple[float | None, float | None]:
    """``(best, last)`` mean validation return over ``results`` (one list of episode returns per
    validation, as ``eval/evaluations.npz`` holds them); a non-finite mean counts as None, and the
    best is over the finite ones (None where there are none)."""
    means = [_finite(np.mean(r)) for r in results]
    finite = [m for m in means if m is not None]
    return (max(finite) if finite else None), (means[-1] if means else None)


def _after_validation(on_validation: Callable[[dict], None]):
    """An SB3 callback for ``MaskableEvalCallback(callback_after_eval=...)``: hands each
    validation's figures to ``on_validation``."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _After(BaseCallback):
        def _on_step(self) -> bool:
            best, last = validation_figures(self.parent.evaluations_results)
            on_validation(
                {
                    "timesteps": int(self.parent.evaluations_timesteps[-1]),
                    "validation_return": last,
                    "best_validation_return": best,
                }
            )
            return True

    return _After()


def _validation_callback(
    cfg: TrainConfig,
    out: Path,
    history: tuple[list, list, list],
    on_validation: Callable[[dict], None] | None = None,
    stop: StopRequest | None = None,
):
    """Validation every ``eval.freq`` steps, continuing ``history`` (a resumed run's earlier
    validations): they stay in ``evaluations.npz``, and a model is kept as ``best/`` only if it
    beats them all. ``on_validation``: called after each (see ``train``). Once ``stop`` is
    requested no validation starts, and one under way is dropped at its next env step (nothing
    of it is recorded)."""
    from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    eval_env = VecMonitor(DummyVecEnv([lambda: validation_env(cfg)]))

    class _Validation(MaskableEvalCallback):
        def init_callback(self, model):
            super().init_callback(model if cfg.algorithm == "maskable_ppo" else MaskedModelProxy(model))

        def _on_step(self) -> bool:
            if stop is not None and stop.requested:
                return False
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.env_method("restart")
            try:
                return super()._on_step()
            except _ValidationDropped:
                return False

        def _log_success_callback(self, locals_, globals_) -> None:  # called on every validation step
            if stop is not None and stop.requested:
                raise _ValidationDropped
            super()._log_success_callback(locals_, globals_)

    callback = _Validation(
        eval_env,
        n_eval_episodes=cfg.eval.episodes,
        eval_freq=max(1, cfg.eval.freq // cfg.n_envs),
        best_model_save_path=str(out / "best"),
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
        callback_after_eval=None if on_validation is None else _after_validation(on_validation),
    )
    timesteps, results, lengths = history
    callback.evaluations_timesteps, callback.evaluations_results, callback.evaluations_length = (
        list(timesteps),
        list(results),
        list(lengths),
    )
    means = [float(np.mean(r)) for r in results if np.all(np.isfinite(r))]
    if means:
        callback.best_mean_reward = max(means)
    return callback


class _ValidationDropped(Exception):
    """A stop was requested during a validation: it ends without a record."""


def _stop_callback(stop: StopRequest):
    """An SB3 callback that ends ``learn`` at the first env step after ``stop`` is requested."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _Stop(BaseCallback):
        def _on_step(self) -> bool:
            return not stop.requested

    return _Stop()


class TrainingStopped(CtGymError):
    """``train`` was stopped by SIGTERM or SIGINT; the model was saved to ``checkpoint`` first.

    ``exit_status`` is the shell's for the signal (143, 130), which ``ctgym train`` exits with.
    """

    def __init__(self, stop: StopRequest, checkpoint: Path, steps: int):
        self.signum, self.exit_status = stop.signum, stop.exit_status
        self.checkpoint, self.steps = checkpoint, steps
        name = signal.Signals(stop.signum).name
        super().__init__(
            f"stopped by {name} at {steps} steps; the model is saved to {checkpoint}: continue with "
            f"--resume {checkpoint}"
        )


def _save_model(model, path: Path) -> Path:
    """``model`` saved to ``path`` atomically: a kill during the save leaves no partial zip there."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.zip")
    model.save(str(tmp))
    os.replace(tmp, path)
    return path


class _Progress:
    """A tqdm bar over the run's env steps (resumed steps counted as done)."""

    @staticmethod
    def callback(total: int):
        from stable_baselines3.common.callbacks import BaseCallback
        from tqdm import tqdm

        class _Bar(BaseCallback):
            def _on_training_start(self) -> None:
                self.bar = tqdm(total=total, initial=self.model.num_timesteps, unit="step", desc="train")

            def _on_step(self) -> bool:
                self.bar.update(self.training_env.num_envs)
                return True

            def _on_training_end(self) -> None:
                self.bar.close()

        return _Bar()


RESUMABLE = (
    "total_timesteps",
    "hyperparameters.learning_rate",
    "eval.freq",
    "checkpoint.freq",
    "device",
    "vec_env",
)
"""The keys of a training YAML that may change on ``--resume`` (and are applied); every other key
must be the run's: a different network, env, pool or validation would not continue the run."""


def _plan_out(out, *, force: bool, resume: Path | None) -> tuple[Path, str]:
    """``(out, plan)``, plan ``"create"``, ``"replace"`` or ``"resume"`` (into the run in ``out``),
    decided without writing anything.

    Raises:
        ConfigError: an unusable path (``ctgym.outdir.check_out_dir``), an existing folder without
            ``force``, or one that is not a ctgym train folder.
    """
    out = check_out_dir(out, beside=force)
    if not out.exists():
        return out, "create"
    is_run = (out / "train.yaml").is_file()
    if resume is not None and is_run:
        return out, "resume"
    if not force:
        raise ConfigError(
            f"output folder {str(out)!r} exists; pass --force to replace it"
            + (" (or --resume a checkpoint of the run in it)" if is_run else "")
        )
    if not is_run and any(out.iterdir()):
        raise ConfigError(f"output folder {str(out)!r} is not empty and not a ctgym train folder; not replacing it")
    return out, "replace"


def _check_resume(cfg: TrainConfig, resume: Path, out: Path, plan: str) -> None:
    """Refuse a resume the run cannot continue: another algorithm, spaces the env does not give,
    or a config that differs from the run's ``train.yaml`` outside ``RESUMABLE``.

    Raises:
        ConfigError: naming the checkpoint, and each changed key with its old and new value.
    """
    from ctgym.agents.masked import check_agent_spaces, run_folder

    if not resume.is_file():
        raise ConfigError(f"checkpoint {str(resume)!r} does not exist")
    if saved_algorithm(resume) != cfg.algorithm:
        raise ConfigError(
            f"checkpoint {str(resume)!r} is a {saved_algorithm(resume)} model; the config trains {cfg.algorithm}"
        )
    check_agent_spaces(resume, cfg.env_config(), what="checkpoint")
    folder = out if plan == "resume" else run_folder(resume)
    if folder is None:
        raise ConfigError(
            f"checkpoint {str(resume)!r} lies in no ctgym train folder (no train.yaml beside it or above its "
            "checkpoints/ folder): --resume continues a run, so give one of its checkpoints"
        )
    ref_path = folder / "train.yaml"
    changed = [
        f"{key} ({old!r} -> {new!r})"
        for key, (old, new) in resume_changes(load_train_config(ref_path), cfg).items()
        if key not in RESUMABLE
    ]
    if changed:
        raise ConfigError(
            f"--resume {str(resume)!r}: the config changes {', '.join(changed)} from the run's {str(ref_path)!r}; "
            f"on resume only {', '.join(RESUMABLE)} may change (train a new run, another --out, for the rest)"
        )


def resume_changes(old: TrainConfig, new: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (old value, new value)}`` of every key two training configs differ in,
    hyperparameters compared with their defaults filled in."""

    def flat(cfg: TrainConfig) -> dict[str, Any]:
        data = cfg.model_dump(mode="json")
        data["hyperparameters"] = cfg.params()
        return flat_keys(data)

    return changed_keys(flat(old), flat(new))


def _prepare_out(out: Path, cfg: TrainConfig, plan: str) -> None:
    """Make ``out`` as ``plan`` says and write ``train.yaml`` (on resume: with the changes applied)."""
    if plan == "replace":
        shutil.rmtree(out)
    if plan != "resume":
        out.mkdir(parents=True)
    write_atomic(out / "train.yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))


def validation_history(out: Path) -> tuple[list, list, list]:
    """``(timesteps, results, ep_lengths)`` of the validations recorded in ``out/eval/evaluations.npz``
    (empty lists where there are none), as ``MaskableEvalCallback`` keeps them."""
    path = out / "eval" / "evaluations.npz"
    if not path.is_file():
        return [], [], []
    try:
        with np.load(path) as data:
            return (
                [int(t) for t in data["timesteps"]],
                [list(map(float, r)) for r in data["results"]],
                [list(map(int, n)) for n in data["ep_lengths"]],
            )
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        raise ConfigError(
            f"the run's validations {str(path)!r} do not read ({exc}); resuming would lose them: move the file "
            "aside to resume without them"
        ) from None


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint of the most steps in the run folder ``out`` (``checkpoints/model_<steps>_steps.zip``),
    or None; one cut short (not a whole zip: the run was killed while saving it) is passed over."""
    steps = {}
    for path in (Path(out) / "checkpoints").glob("model_*_steps.zip"):
        number = path.name.removeprefix("model_").removesuffix("_steps.zip")
        if number.isdigit() and zipfile.is_zipfile(path):
            steps[int(number)] = path
    return steps[max(steps)] if steps else None


def build_model(cfg: TrainConfig, vec, tensorboard_log: str | None):
    """The algorithm of ``cfg`` on ``vec``, with the sphere features extractor and ``cfg.policy.head``."""
    cls = algorithm_class(cfg.algorithm)
    extractor = {"channels": cfg.policy.channels, "layers": cfg.policy.layers}
    if cfg.policy.head == "pixel":
        policy = MaskablePixelPolicy if cfg.algorithm == "maskable_ppo" else PixelPolicy
        policy_kwargs = {
            "features_extractor_class": SpherePixelExtractor,
            "features_extractor_kwargs": extractor,
            "head_arch": list(cfg.policy.net_arch),
        }
    else:
        policy = "MultiInputPolicy"
        policy_kwargs = {
            "features_extractor_class": SphereConvExtractor,
            "features_extractor_kwargs": extractor,
            "net_arch": list(cfg.policy.net_arch),
        }
    return cls(
        policy,
        vec,
        seed=cfg.seed,
        device=cfg.device,
        tensorboard_log=tensorboard_log,
        policy_kwargs=policy_kwargs,
        verbose=0,
        **cfg.params(),
    )


def _build_pose_table(cfg: TrainConfig) -> None:
    """Read or build the env's pose table (``ctgym.robot.table``) once here, where the workers
    (which may not start processes of their own) find it, instead of in every worker."""
    from ctgym.dataset_build import store_pose_table

    env_config = cfg.env_config()
    if env_config.robot.pose_table:
        store_pose_table(env_config, cfg.env.measurement_store)


def train(
    config: str | Path | TrainConfig | dict,
    out: str | Path,
    *,
    resume: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
    callbacks: Sequence = (),
    on_validation: Callable[[dict], None] | None = None,
):
    """Train as ``config`` says, writing the output folder ``out`` (see the module docstring).

    Args:
        config: a ``TrainConfig``, a mapping, a built-in name or a YAML path.
        out: the output folder.
        resume: a checkpoint ``.zip`` of the same algorithm, in its run's folder, to continue from.
        force: replace an existing ``out``.
        progress: show a progress bar.
        callbacks: extra SB3 callbacks.
        on_validation: called after each validation with ``{"timesteps", "validation_return",
            "best_validation_return"}`` (env steps; the mean return of this validation and the
            best of all the run's, None where not finite), as ``summary.json`` gives them.

    Returns:
        The trained model.

    Raises:
        ConfigError: a bad config, a device this machine lacks, an unusable or existing ``out``
            or ``env.measurement_store``, a checkpoint of another algorithm, of other spaces, or
            whose run's config differs outside ``RESUMABLE``; all before ``out`` is touched.
        TrainingStopped: SIGTERM or SIGINT before ``total_timesteps``, after saving a checkpoint.
    """
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.vec_env import VecMonitor

    # everything is checked before the output folder is touched: a failed start leaves it as it was
    cfg = load_train_config(config)
    if resume is not None and not str(resume).strip():
        raise ConfigError("--resume is empty; name a checkpoint .zip of the run")
    resume = None if resume is None else Path(resume)
    out, plan = _plan_out(out, force=force, resume=resume)
    check_device(cfg.device, "set device: cpu in the training YAML")
    if cfg.env.measurement_store is not None:
        check_store(cfg.env.measurement_store)
    if resume is not None:
        _check_resume(cfg, resume, out, plan)
    if importlib.util.find_spec("tensorboard") is None:
        raise CtGymError(
            "ctgym train writes TensorBoard logs and needs the tensorboard package: pip install 'ctgym[train]'"
        )
    history = validation_history(out) if plan == "resume" else ([], [], [])
    _prepare_out(out, cfg, plan)
    _build_pose_table(cfg)
    vec = VecMonitor(
        make_vec_env(
            cfg.n_envs,
            subprocess=cfg.vec_env == "subprocess",
            config=cfg.env.config,
            sample=cfg.env.train_samples,
            seed=cfg.seed,
            overrides=cfg.env.overrides or None,
            measurement_store=cfg.env.measurement_store,
        )
    )
    tb = str(out / "tb")
    # a SIGTERM or SIGINT ends learning at the next env step and saves a checkpoint (TrainingStopped)
    with stop_on_signal() as stop:
        validation = None
        try:
            if resume is None:
                model = build_model(cfg, vec, tb)
            else:  # the resumable keys that live in the model are set before SB3 rebuilds its schedules
                model = algorithm_class(cfg.algorithm).load(
                    str(resume),
                    env=vec,
                    device=cfg.device,
                    tensorboard_log=tb,
                    learning_rate=cfg.params()["learning_rate"],
                )
            start_steps = int(model.num_timesteps)
            cbs = [_stop_callback(stop), *callbacks]
            if cfg.checkpoint.freq > 0:
                cbs.append(
                    CheckpointCallback(max(1, cfg.checkpoint.freq // cfg.n_envs), str(out / "checkpoints"), "model")
                )
            if cfg.eval.freq > 0:
                validation = _validation_callback(cfg, out, history, on_validation, stop)
                cbs.append(validation)
            if progress:
                cbs.append(_Progress.callback(cfg.total_timesteps))
            t0 = time.perf_counter()
            remaining = max(0, cfg.total_timesteps - start_steps)
            if remaining:
                model.learn(
                    total_timesteps=remaining,
                    callback=CallbackList(cbs),
                    reset_num_timesteps=resume is None,
                    tb_log_name=cfg.name,
                )
            wall_s = time.perf_counter() - t0
            if stop.requested and model.num_timesteps < cfg.total_timesteps:
                # where CheckpointCallback and latest_checkpoint put a checkpoint of its step count
                steps = int(model.num_timesteps)
                checkpoint = _save_model(model, out / "checkpoints" / f"model_{steps}_steps.zip")
                raise TrainingStopped(stop, checkpoint, steps)
            _save_model(model, out / "model.zip")
            best, last = validation_figures(validation.evaluations_results if validation is not None else history[1])
            summary = {
                "algorithm": cfg.algorithm,
                "num_timesteps": int(model.num_timesteps),
                "resumed_from": None if resume is None else str(resume),
                "resumed_at_timesteps": start_steps if resume is not None else None,
                "wall_s": wall_s,
                "steps_per_s": (int(model.num_timesteps) - start_steps) / wall_s if wall_s > 0 else None,
                # over every validation in eval/evaluations.npz, a resumed run's earlier ones included
                "best_val_mean_reward": best,
                "last_val_mean_reward": last,
            }
            write_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False))
        finally:
            if validation is not None:
                validation.eval_env.close()
            vec.close()
    return model


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None
