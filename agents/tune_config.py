"""The tune YAML (``configs/tune/*.yaml``): a study of ``ctgym tune`` over a training YAML's keys.

``load_tune_config("tune_tiny")`` reads the built-in ``configs/tune/tune_tiny.yaml``; any other
string is a path. Everything is checked here, before Ray starts: an unknown key or a wrong type
(named with what is allowed), an empty space, a space key the training YAML schema does not have
(named with the keys allowed where it went wrong), a range that is empty or not positive for
``loguniform``, a continuous distribution over an integer key, a value at either end of a range
(or any choice) that the training YAML refuses, and a scheduler that does not fit the base run.
"""

from __future__ import annotations

import math
import types
import typing
from pathlib import Path
from typing import Any, Literal

from ctgym.agents.config import (
    ALGORITHM_PARAMS,
    REWARD_KEYS,
    EnvSection,
    TrainConfig,
    _format,
    load_train_config,
    read_yaml_source,
)
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ctgym.config import Config, _merge, _nest, config_dir
from ctgym.errors import ConfigError

__all__ = [
    "Distribution",
    "SchedulerSection",
    "TuneStudy",
    "builtin_tune_config_names",
    "load_tune_config",
    "trial_config",
]

OVERRIDES = "env.overrides"
"""The space keys under this prefix are dotted env config keys (``env.overrides`` of the training YAML)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, validate_default=True)


class Distribution(_Section):
    """Where one key is sampled: exactly one of ``loguniform: [lo, hi]`` (0 < lo < hi),
    ``uniform: [lo, hi]`` (lo < hi) or ``choice: [v1, v2, ...]`` (any YAML values)."""

    loguniform: list[float] | None = Field(None, min_length=2, max_length=2)
    uniform: list[float] | None = Field(None, min_length=2, max_length=2)
    choice: list[Any] | None = Field(None, min_length=1)

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("loguniform", "uniform", "choice") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"a distribution is exactly one of loguniform: [lo, hi], uniform: [lo, hi], choice: [...]; got "
                f"{', '.join(given) or 'none'}"
            )
        for kind in ("loguniform", "uniform"):
            bounds = getattr(self, kind)
            if bounds is None:
                continue
            lo, hi = bounds
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{kind}: [{lo}, {hi}] is not a range; give [lo, hi] with finite lo < hi")
            if kind == "loguniform" and lo <= 0:
                raise ValueError(f"loguniform: [{lo}, {hi}] needs lo > 0")
        return self

    @property
    def kind(self) -> str:
        return next(k for k in ("loguniform", "uniform", "choice") if getattr(self, k) is not None)

    def values_to_check(self) -> list[Any]:
        """The values the training YAML must accept: both ends of a range, or every choice."""
        return list(getattr(self, self.kind))


class SchedulerSection(_Section):
    """ASHA early stopping (``ray.tune.schedulers.ASHAScheduler``), in env steps (all envs together,
    as ``total_timesteps`` and ``eval.freq``): a trial is compared with the others at its first
    validation past ``grace_period``, ``grace_period * reduction_factor``, ... and kept only in
    the best ``1 / reduction_factor`` of them, up to ``max_t``."""

    type: Literal["asha"] = "asha"
    grace_period: int = Field(..., ge=1, description="env steps before a trial may be stopped")
    reduction_factor: float = Field(4.0, gt=1, description="1 / the fraction of trials kept at each rung")
    max_t: int | None = Field(None, ge=1, description="env steps of the last rung; None: the base's total_timesteps")


class Resources(_Section):
    cpu: float = Field(1.0, gt=0, description="CPUs Ray reserves for each trial")
    gpu: float = Field(0.0, ge=0, description="GPUs Ray reserves for each trial")


class TuneStudy(_Section):
    """One ``ctgym tune`` study: ``num_samples`` trials, each a ``ctgym train`` run of ``base``
    with the keys of ``space`` sampled."""

    base: str = Field(..., min_length=1, description="the training YAML: a built-in name (tiny_smoke) or a path")
    space: dict[str, Distribution] = Field(..., description="dotted training-YAML keys -> their distribution")
    num_samples: int = Field(..., ge=1, le=10_000, description="trials")
    scheduler: SchedulerSection
    metric: Literal["validation_return"] = Field(
        "validation_return", description="the mean return of a trial's latest validation"
    )
    mode: Literal["max"] = "max"
    resources_per_trial: Resources = Resources()
    seed: int = Field(0, ge=0, description="seed of the sampling of the space")

    def base_config(self) -> TrainConfig:
        return load_train_config(self.base)

    def max_t(self, base: TrainConfig) -> int:
        """The scheduler's last rung, env steps."""
        return self.scheduler.max_t if self.scheduler.max_t is not None else base.total_timesteps


def builtin_tune_config_names() -> list[str]:
    folder = config_dir() / "tune"
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def load_tune_config(config: str | Path | TuneStudy | dict) -> TuneStudy:
    """A validated ``TuneStudy`` from a built-in name, a YAML path, a mapping or a ``TuneStudy``,
    checked against its base training YAML (see the module docstring).

    Raises:
        ConfigError: naming the key, the value and what is allowed.
    """
    data, source = read_yaml_source(config, TuneStudy, "tune", builtin_tune_config_names())
    try:
        study = TuneStudy.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {_format(exc, TuneStudy)}") from None
    _check_study(study, source)
    return study


def _check_study(study: TuneStudy, source: str) -> None:
    try:
        base = study.base_config()
    except ConfigError as exc:
        raise ConfigError(f"{source}: base {study.base!r}: {exc}") from None
    if not study.space:
        raise ConfigError(
            f"{source}: space is empty; name at least one training-YAML key, e.g. "
            "hyperparameters.learning_rate: {loguniform: [1.0e-4, 1.0e-3]}"
        )
    for key, dist in study.space.items():
        annotation = _key_annotation(key, base.algorithm, source)
        if dist.kind != "choice" and not _admits_float(annotation):
            raise ConfigError(
                f"{source}: space.{key} is not a real number ({_type_name(annotation)}); sample it with "
                f"choice: [...], not {dist.kind}"
            )
        for value in dist.values_to_check():
            try:
                trial_config(base, {key: value})
            except ConfigError as exc:
                raise ConfigError(f"{source}: space.{key} = {value!r} is refused by the base: {exc}") from None
    if base.eval.freq == 0 and "eval.freq" not in study.space:
        raise ConfigError(
            f"{source}: the base {study.base!r} has eval.freq 0 (no validations); a study compares trials by "
            "their validations, so give the base an eval.freq > 0"
        )
    max_t = study.max_t(base)
    if study.scheduler.grace_period > max_t:
        raise ConfigError(
            f"{source}: scheduler.grace_period ({study.scheduler.grace_period} env steps) exceeds scheduler.max_t "
            f"({max_t}{'' if study.scheduler.max_t is not None else ', the base total_timesteps'})"
        )
    if base.device != "cpu" and study.resources_per_trial.gpu == 0:
        raise ConfigError(
            f"{source}: the base trains on device {base.device!r}, but resources_per_trial.gpu is 0 (Ray would "
            "hide every GPU from the trials); give resources_per_trial.gpu > 0 or a base on device cpu"
        )


def _key_annotation(key: str, algorithm: str, source: str):
    """The type annotation of the training-YAML key ``key`` (dotted; ``hyperparameters.*`` of
    ``algorithm``, ``env.overrides.*`` of the env config).

    Raises:
        ConfigError: a key the schema does not have, naming the keys allowed where it went wrong.
    """
    parts = key.split(".")
    model: type[BaseModel] = TrainConfig
    done: list[str] = []
    for i, part in enumerate(parts):
        if model is TrainConfig and part == "hyperparameters":
            field_model: type[BaseModel] | None = ALGORITHM_PARAMS[algorithm]
        elif model is EnvSection and part == "overrides":
            field_model = Config
        else:
            field = model.model_fields.get(part)
            if field is None:
                of = f" of {algorithm}" if done == ["hyperparameters"] else ""
                raise ConfigError(
                    f"{source}: space key {key!r}: unknown key {'.'.join([*done, part])!r}{of} in the training YAML; "
                    f"allowed there: {', '.join(model.model_fields)}"
                )
            annotation = field.annotation
            if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
                if i != len(parts) - 1:
                    raise ConfigError(
                        f"{source}: space key {key!r}: {'.'.join([*done, part])} is a value, not a section"
                    )
                return annotation
            field_model = annotation
        model = field_model
        done.append(part)
    raise ConfigError(
        f"{source}: space key {key!r} is a section, not a value; name one of its keys: "
        f"{', '.join(f'{key}.{k}' for k in model.model_fields)}"
    )


def _admits_float(annotation) -> bool:
    if annotation is float:
        return True
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return float in typing.get_args(annotation)
    return False


def _type_name(annotation) -> str:
    return getattr(annotation, "__name__", None) or str(annotation)


def _value_at(config: BaseModel, dotted: str) -> Any:
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def trial_config(base: TrainConfig, params: dict[str, Any]) -> TrainConfig:
    """``base`` with the dotted keys of ``params`` set (a key under ``env.overrides.`` is set as
    that env config key), validated as a training YAML. A reward key (``REWARD_KEYS``) changes the
    training env's reward only: the validation keeps the base's (``eval.overrides``), so that every
    trial's validation return is scored by one reward.

    Raises:
        ConfigError: a value the training YAML refuses.
    """
    data = base.model_dump(mode="json")
    for key, value in params.items():
        value = value.item() if hasattr(value, "item") else value  # a NumPy scalar of Ray's sampling
        if key.startswith(OVERRIDES + "."):
            env_key = key.removeprefix(OVERRIDES + ".")
            data["env"]["overrides"] = _merge(_nest(data["env"]["overrides"]), _nest({env_key: value}))
            if env_key in REWARD_KEYS and env_key not in base.eval.overrides:
                data["eval"]["overrides"][env_key] = _value_at(base.env_config(), env_key)
            continue
        node = data
        *sections, leaf = key.split(".")
        for part in sections:
            node = node.setdefault(part, {})
        node[leaf] = value
    return load_train_config(data)
