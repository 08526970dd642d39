"""The training configuration (``configs/train/*.yaml``), validated like the env's config.

``load_train_config("maskable_ppo")`` reads the built-in ``configs/train/maskable_ppo.yaml``;
any other string is a path. An unknown key, a wrong type or an out-of-range value raises
``ConfigError`` naming the key, the value and what is allowed; so does an env config that
does not load, a sample name that does not resolve, or validation samples that overlap the
training samples.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ctgym.config import Config, _merge, _nest, _parse_device, config_dir, load_config
from ctgym.errors import ConfigError, CtGymError

__all__ = [
    "ALGORITHM_PARAMS",
    "REWARD_KEYS",
    "CheckpointSection",
    "DQNParams",
    "EnvSection",
    "EvalSection",
    "PPOParams",
    "PolicySection",
    "TrainConfig",
    "builtin_train_config_names",
    "changed_keys",
    "flat_keys",
    "load_train_config",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, validate_default=True)


class EnvSection(_Section):
    """The environment trained and validated on."""

    config: str = Field("fast", description="env config: built-in name (tiny, fast, paper) or YAML path")
    overrides: dict[str, Any] = Field(default_factory=dict, description="dotted env config overrides")
    train_samples: str = Field("random:train", description="samples of training episodes (a split, a pool, a name)")
    val_samples: str = Field("random:val", description="samples of the validation episodes")
    measurement_store: str | None = Field(
        None, description="measurement data set folder (ctgym dataset build) the training envs read; None: simulate"
    )


class PolicySection(_Section):
    """The policy network: the sphere-convolution features extractor and the heads above it."""

    channels: int = Field(32, ge=1, le=1024, description="hidden channels of the sphere convolutions")
    layers: int = Field(2, ge=1, le=16, description="sphere convolutions")
    net_arch: list[int] = Field(default_factory=lambda: [64, 64], description="hidden sizes of the heads")
    head: Literal["pooled", "pixel"] = Field(
        "pooled",
        description="pooled: a dense layer from the pooled sphere features to every pixel's logit; pixel: each "
        "pixel's logit from its own features and the pooled ones, by one MLP shared by all pixels "
        "(ctgym.agents.pixel_head; maskable_ppo and ppo)",
    )


REWARD_KEYS = (
    "env.reward",
    "env.reward_reference",
    "env.motion_cost_per_s",
    "env.streak_weight",
    "env.invalid_penalty",
)
"""The env config keys that change the reward alone (not the observation or action spaces): the
keys ``eval.overrides`` may set."""


class EvalSection(_Section):
    """Validation during training (masked, deterministic, on fixed validation samples)."""

    freq: int = Field(2048, ge=0, description="env steps (all envs together) between evaluations; 0: none")
    episodes: int = Field(4, ge=1, le=1000, description="validation episodes per evaluation")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="dotted env config overrides of the validation env alone, on top of env.overrides: keys of "
        "REWARD_KEYS, so that runs trained on other reward weights are validated on one reward",
    )

    @field_validator("overrides")
    @classmethod
    def _reward_keys_only(cls, value: dict[str, Any]) -> dict[str, Any]:
        other = [k for k in value if k not in REWARD_KEYS]
        if other:
            raise ValueError(
                f"eval.overrides sets {', '.join(map(repr, other))}; it may set only the reward's keys: "
                f"{', '.join(REWARD_KEYS)}"
            )
        return value


class CheckpointSection(_Section):
    freq: int = Field(10_000, ge=0, description="env steps (all envs together) between checkpoints; 0: none")


class PPOParams(_Section):
    """``MaskablePPO`` / ``PPO`` hyperparameters (Stable-Baselines3's names and meanings)."""

    learning_rate: float = Field(3e-4, ge=0)
    n_steps: int = Field(128, ge=1, description="steps per env per rollout")
    batch_size: int = Field(64, ge=1)
    n_epochs: int = Field(10, ge=1)
    gamma: float = Field(0.99, ge=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    normalize_advantage: bool = True


class DQNParams(_Section):
    """``DQN`` hyperparameters (Stable-Baselines3's names and meanings)."""

    learning_rate: float = Field(1e-4, ge=0)
    buffer_size: int = Field(50_000, ge=1)
    learning_starts: int = Field(500, ge=0)
    batch_size: int = Field(32, ge=1)
    tau: float = Field(1.0, gt=0, le=1)
    gamma: float = Field(0.99, ge=0, le=1)
    train_freq: int = Field(4, ge=1)
    gradient_steps: int = Field(1, ge=-1)
    target_update_interval: int = Field(1000, ge=1)
    exploration_fraction: float = Field(0.2, gt=0, le=1)
    exploration_initial_eps: float = Field(1.0, ge=0, le=1)
    exploration_final_eps: float = Field(0.05, ge=0, le=1)
    max_grad_norm: float = Field(10.0, gt=0)


ALGORITHM_PARAMS: dict[str, type[_Section]] = {"maskable_ppo": PPOParams, "ppo": PPOParams, "dqn": DQNParams}
"""The hyperparameter model of each algorithm name."""


class TrainConfig(_Section):
    """One training run: env, algorithm, budget, seeds, network, validation and checkpoints.

    ``maskable_ppo`` (sb3-contrib) never samples a masked pixel; ``ppo`` and ``dqn``
    (Stable-Baselines3) learn from the env's invalid-action penalty, so the env must keep
    ``env.invalid_action: penalty``. Every evaluation and ``ctgym.agents.load`` pass the mask.
    """

    name: str = "train"
    env: EnvSection = EnvSection()
    algorithm: Literal["maskable_ppo", "ppo", "dqn"] = "maskable_ppo"
    total_timesteps: int = Field(100_000, ge=1, description="env steps of the whole run, resumed parts included")
    n_envs: int = Field(2, ge=1, le=256, description="parallel training environments")
    vec_env: Literal["dummy", "subprocess"] = Field("subprocess", description="in-process or one process per env")
    seed: int = Field(0, ge=0, description="seed of the model and the envs (env i gets seed + i)")
    device: str = Field("cpu", description="torch device of the networks: 'cpu', 'cuda', 'cuda:N', 'mps'")
    policy: PolicySection = PolicySection()
    hyperparameters: dict[str, Any] = Field(
        default_factory=dict, description="the algorithm's, see PPOParams/DQNParams"
    )
    eval: EvalSection = EvalSection()
    checkpoint: CheckpointSection = CheckpointSection()

    @field_validator("device")
    @classmethod
    def _device_form(cls, value: str) -> str:
        try:  # its form here; whether this machine has it, where training starts
            _parse_device(value)
        except ValueError as exc:
            raise ValueError(f"device = {value!r}: {exc}") from None
        return value

    @model_validator(mode="after")
    def _check(self):
        params_model = ALGORITHM_PARAMS[self.algorithm]
        try:
            params_model.model_validate(self.hyperparameters)
        except ValidationError as exc:
            raise ValueError(_format(exc, params_model, "hyperparameters")) from None
        if self.policy.head == "pixel" and self.algorithm == "dqn":
            raise ValueError("policy.head = 'pixel' is a policy head of maskable_ppo and ppo, not of dqn")
        return self

    def params(self) -> dict[str, Any]:
        """The algorithm's hyperparameters, defaults filled in."""
        return ALGORITHM_PARAMS[self.algorithm].model_validate(self.hyperparameters).model_dump()

    def env_config(self) -> Config:
        return load_config(self.env.config, self.env.overrides)

    def validation_overrides(self) -> dict[str, Any]:
        """The env config overrides of the validation env: ``env.overrides``, then ``eval.overrides``."""
        return _merge(_nest(self.env.overrides), _nest(self.eval.overrides))


def _format(exc: ValidationError, model: type[BaseModel], prefix: str = "") -> str:
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        key = ".".join([prefix, *loc] if prefix else loc) or "<root>"
        if err["type"] == "extra_forbidden":
            node = model
            for part in loc[:-1]:
                ann = node.model_fields[part].annotation if part in node.model_fields else None
                node = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
                if node is None:
                    break
            allowed = ", ".join(node.model_fields) if node is not None else ""
            lines.append(f"unknown key {key!r}; allowed: {allowed}")
        elif err["type"] == "value_error":
            lines.append(str(err["msg"]).removeprefix("Value error, "))
        else:
            lines.append(f"{key} = {err.get('input')!r}: {err['msg']}")
    return "; ".join(lines)


def _check_env(cfg: TrainConfig, source: str) -> None:
    from ctgym.samples import get_sample
    from ctgym.samples.catalog import is_sample_set, sample_seeds

    try:
        env_cfg = cfg.env_config()
    except ConfigError as exc:
        raise ConfigError(f"{source}: env.config {cfg.env.config!r}: {exc}") from None
    if cfg.eval.overrides:
        try:
            load_config(cfg.env.config, cfg.validation_overrides())
        except ConfigError as exc:
            raise ConfigError(f"{source}: eval.overrides {cfg.eval.overrides!r}: {exc}") from None
    if cfg.algorithm != "maskable_ppo" and env_cfg.env.invalid_action != "penalty":
        raise ConfigError(
            f"{source}: algorithm {cfg.algorithm!r} learns from the invalid-action penalty; "
            f"env.invalid_action must be 'penalty', got {env_cfg.env.invalid_action!r}"
        )
    seeds = {}
    for key in ("train_samples", "val_samples"):
        spec = getattr(cfg.env, key)
        try:
            if not is_sample_set(spec):
                get_sample(spec)
            seeds[key] = sample_seeds(spec)
        except CtGymError as exc:
            raise ConfigError(f"{source}: env.{key} = {spec!r}: {exc}") from None
    train, val = seeds["train_samples"], seeds["val_samples"]
    if (train is None and cfg.env.train_samples == cfg.env.val_samples) or (
        train is not None and val is not None and set(train) & set(val)
    ):
        raise ConfigError(
            f"{source}: env.val_samples {cfg.env.val_samples!r} overlaps env.train_samples "
            f"{cfg.env.train_samples!r}; validate on samples never trained on (e.g. 'random:val')"
        )


def flat_keys(data: dict) -> dict[str, Any]:
    """``{dotted key: value}`` of the leaves of the nested mapping ``data`` (an empty mapping is a leaf)."""
    items: dict[str, Any] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            items[prefix] = value

    walk("", data)
    return items


def changed_keys(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{key: (old value, new value)}`` of every key two flat mappings (``flat_keys``) differ in, sorted."""
    return {k: (old.get(k), new.get(k)) for k in sorted(old.keys() | new.keys()) if old.get(k) != new.get(k)}


def builtin_train_config_names() -> list[str]:
    folder = config_dir() / "train"
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def read_yaml_source(config: Any, model: type[BaseModel], kind: str, names: list[str]) -> tuple[dict, str]:
    """The mapping of a ``kind`` config (``"train"``, ``"tune"``) and the name errors give its source:
    from a ``model`` instance, a mapping, a built-in name (one of ``names``, a YAML in the
    configs' ``kind`` folder) or a YAML path.

    Raises:
        ConfigError: neither a built-in nor a file, not valid YAML, or not a mapping.
    """
    if isinstance(config, model):
        return config.model_dump(), f"{kind} config"
    if isinstance(config, dict):
        return dict(config), f"{kind} config"
    source = str(config)
    path = config_dir() / kind / f"{source}.yaml" if source in names else Path(source)
    if not path.is_file():
        raise ConfigError(f"{kind} config {source!r} is neither a built-in ({', '.join(names)}) nor a file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a {kind} config is a mapping of keys, got {type(data).__name__}")
    return data, source


def load_train_config(config: str | Path | TrainConfig | dict, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """A validated ``TrainConfig`` from a built-in name, a YAML path, a mapping or a ``TrainConfig``.

    ``overrides``: top-level or nested keys replacing those of the file (e.g. ``{"seed": 3}``).

    Raises:
        ConfigError: naming the key, the value and what is allowed.
    """
    data, source = read_yaml_source(config, TrainConfig, "train", builtin_train_config_names())
    for key, value in (overrides or {}).items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    try:
        cfg = TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {_format(exc, TrainConfig)}") from None
    _check_env(cfg, source)
    return cfg
