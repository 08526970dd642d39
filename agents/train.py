"""Training SB3 agents on ``ctgym/RoboticCT-v0`` from a ``TrainConfig`` (``ctgym train``).

``train(config, out)`` builds the vectorised training envs (``env.train_samples``, env ``i``
seeded ``seed + i``), the algorithm (``MaskablePPO`` by default, ``PPO`` or ``DQN`` for
comparison) with the sphere-convolution features extractor, and learns, with:

* validation: ``MaskableEvalCallback`` every ``eval.freq`` steps on the same
  ``eval.episodes`` validation samples (member ``k`` of ``env.val_samples`` with seed
  ``seed + k``), deterministic and masked for every algorithm; the best model is kept;
* checkpoints every ``checkpoint.freq`` steps; ``resume=CHECKPOINT`` continues the step
  count (``reset_num_timesteps=False``) up to ``total_timesteps``;
* TensorBoard logs and a progress bar.

Output folder (refused when it exists, unless ``force``, or ``resume`` into it)::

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
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from ctgym.agents.config import TrainConfig, load_train_config
from ctgym.agents.features import SphereConvExtractor
from ctgym.agents.masked import MaskedModelProxy, algorithm_class, saved_algorithm
from ctgym.agents.pixel_head import MaskablePixelPolicy, PixelPolicy, SpherePixelExtractor

from ctgym.errors import ConfigError, CtGymError

__all__ = ["FixedSamples", "make_env_fn", "make_vec_env", "train", "validation_env"]


def make_env_fn(
    config="fast", sample="random", seed: int = 0, torch_threads: int | None = None, **env_kwargs: Any
) -> Callable[[], gym.Env]:
    """A picklable factory of one ``ctgym/RoboticCT-v0`` (for ``SubprocVecEnv``).

    ``seed`` seeds the env's action space; its episodes are seeded by the first ``reset``
    (``make_vec_env`` gives env ``i`` the seed ``seed + i``). ``torch_threads``: set the torch
    CPU threads of the process that builds the env (a subprocess worker); None leaves them.
    """

    def _make() -> gym.Env:
        import ctgym  # noqa: F401  (registers the id in the subprocess)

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
        make_env_fn(config, sample, seed + i, torch_threads if subprocess else None, **env_kwargs)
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
    episode ``k`` seeded ``seed + k`` (call ``restart()`` before each validation)."""
    from ctgym.samples import sample_names

    names = sample_names(cfg.env.val_samples)[: cfg.eval.episodes]
    # options of the env are resolved in the worker, so the val env uses the first name as its
    # default; the store is a cache of simulated images: reading it changes no figure, and spares
    # each validation the scout scans of its samples
    env_fn = make_env_fn(
        cfg.env.config,
        names[0],
        cfg.seed,
        overrides=cfg.env.overrides or None,
        measurement_store=cfg.env.measurement_store,
    )
    return FixedSamples(env_fn(), names, seed=cfg.seed)


def _validation_callback(cfg: TrainConfig, out: Path):
    from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    eval_env = VecMonitor(DummyVecEnv([lambda: validation_env(cfg)]))

    class _Validation(MaskableEvalCallback):
        def init_callback(self, model):
            super().init_callback(model if cfg.algorithm == "maskable_ppo" else MaskedModelProxy(model))

        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.env_method("restart")
            return super()._on_step()

    return _Validation(
        eval_env,
        n_eval_episodes=cfg.eval.episodes,
        eval_freq=max(1, cfg.eval.freq // cfg.n_envs),
        best_model_save_path=str(out / "best"),
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
    )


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


def _prepare_out(out: Path, cfg: TrainConfig, *, force: bool, resume: Path | None) -> None:
    if out.exists():
        is_run = (out / "train.yaml").is_file()
        if resume is not None and is_run:
            return
        if not force:
            raise ConfigError(
                f"output folder {str(out)!r} exists; pass --force to replace it"
                + (" (or --resume a checkpoint of the run in it)" if is_run else "")
            )
        if not is_run and any(out.iterdir()):
            raise ConfigError(f"output folder {str(out)!r} is not empty and not a ctgym train folder; not replacing it")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    _write_atomic(out / "train.yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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
    from ctgym.dataset import store_pose_table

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
):
    """Train as ``config`` says, writing the output folder ``out`` (see the module docstring).

    Args:
        config: a ``TrainConfig``, a mapping, a built-in name or a YAML path.
        out: the output folder.
        resume: a checkpoint ``.zip`` of the same algorithm to continue from.
        force: replace an existing ``out``.
        progress: show a progress bar.
        callbacks: extra SB3 callbacks.

    Returns:
        The trained model.

    Raises:
        ConfigError: a bad config, an existing ``out``, a checkpoint of another algorithm.
    """
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.vec_env import VecMonitor

    cfg = load_train_config(config)
    out = Path(out)
    resume = None if resume is None else Path(resume)
    if resume is not None:
        if not resume.is_file():
            raise ConfigError(f"checkpoint {str(resume)!r} does not exist")
        if saved_algorithm(resume) != cfg.algorithm:
            raise ConfigError(
                f"checkpoint {str(resume)!r} is a {saved_algorithm(resume)} model; the config trains {cfg.algorithm}"
            )
    if importlib.util.find_spec("tensorboard") is None:
        raise CtGymError(
            "ctgym train writes TensorBoard logs and needs the tensorboard package: pip install 'ctgym[train]'"
        )
    _prepare_out(out, cfg, force=force, resume=resume)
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
    try:
        if resume is None:
            model = build_model(cfg, vec, tb)
        else:
            model = algorithm_class(cfg.algorithm).load(str(resume), env=vec, device=cfg.device, tensorboard_log=tb)
        start_steps = int(model.num_timesteps)
        cbs = list(callbacks)
        if cfg.checkpoint.freq > 0:
            cbs.append(CheckpointCallback(max(1, cfg.checkpoint.freq // cfg.n_envs), str(out / "checkpoints"), "model"))
        validation = _validation_callback(cfg, out) if cfg.eval.freq > 0 else None
        if validation is not None:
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
        tmp = out / "model.tmp.zip"
        model.save(str(tmp))
        os.replace(tmp, out / "model.zip")
        summary = {
            "algorithm": cfg.algorithm,
            "num_timesteps": int(model.num_timesteps),
            "resumed_from": None if resume is None else str(resume),
            "resumed_at_timesteps": start_steps if resume is not None else None,
            "wall_s": wall_s,
            "steps_per_s": (int(model.num_timesteps) - start_steps) / wall_s if wall_s > 0 else None,
            "best_val_mean_reward": _finite(validation.best_mean_reward) if validation is not None else None,
            "last_val_mean_reward": _finite(validation.last_mean_reward) if validation is not None else None,
        }
        _write_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False))
        if validation is not None:
            validation.eval_env.close()
    finally:
        vec.close()
    return model


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None
