"""A trained SB3 model behind the baselines' ``predict``, which always passes the action mask.

``MaskablePPO`` (sb3-contrib) gets the mask as ``action_masks``. ``PPO`` and ``DQN``
(Stable-Baselines3) know no masks, so their choice is made here: the masked argmax of the
policy's logits (PPO, deterministic) or of the Q-values (DQN), or a draw from the policy's
distribution renormalised over the valid pixels (PPO, stochastic; in float64, so thousands of
masked pixels lose no probability to rounding). DQN's stochastic ``predict`` is its greedy one
(epsilon exploration belongs to training). No masked pixel is ever returned.

An agent trained with the env's stop action (``env.stop_action``: ``Discrete(npix + 1)``) gets
the observation's pixel mask with the stop action, always valid, appended.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ctgym.errors import ConfigError

__all__ = [
    "ALGORITHM_CLASSES",
    "MaskedAgent",
    "algorithm_class",
    "check_agent_spaces",
    "resolve_model_path",
    "run_folder",
    "saved_algorithm",
    "saved_spaces",
    "space_overrides",
    "trained_env_config",
]

ALGORITHM_CLASSES = {"maskable_ppo": "MaskablePPO", "ppo": "PPO", "dqn": "DQN"}
"""The SB3 class name of each ``TrainConfig.algorithm``."""


def algorithm_class(name: str):
    """The SB3 class of an algorithm name (``"maskable_ppo"``, ``"ppo"``, ``"dqn"``)."""
    if name == "maskable_ppo":
        from sb3_contrib import MaskablePPO

        return MaskablePPO
    if name == "ppo":
        from stable_baselines3 import PPO

        return PPO
    if name == "dqn":
        from stable_baselines3 import DQN

        return DQN
    raise ConfigError(f"unknown algorithm {name!r}; allowed: {', '.join(ALGORITHM_CLASSES)}")


def _saved_data(path: Path) -> dict:
    """The JSON ``data`` entry of an SB3 ``.zip`` (class parameters, spaces serialised).

    Raises:
        ConfigError: not a zip holding SB3's ``data`` mapping.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"agent {str(path)!r} is not a model saved by ctgym train / SB3 ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"agent {str(path)!r} is not a model saved by ctgym train / SB3 (its data is no mapping)")
    return data


def saved_algorithm(path: str | Path) -> str:
    """The algorithm name of an SB3 ``.zip`` (read from its policy class, without loading it).

    Raises:
        ConfigError: not a file SB3 saved, or a policy of another algorithm.
    """
    policy_class = _saved_data(Path(path)).get("policy_class", {})
    if not isinstance(policy_class, dict):
        policy_class = {}
    module = str(policy_class.get("__module__", ""))
    if module == "ctgym.agents.pixel_head" and policy_class.get("ctgym_algorithm") in ALGORITHM_CLASSES:
        return str(policy_class["ctgym_algorithm"])
    if module.startswith("sb3_contrib.common.maskable"):
        return "maskable_ppo"
    if module.startswith("stable_baselines3.dqn"):
        return "dqn"
    if module.startswith("stable_baselines3.common.policies"):
        return "ppo"
    raise ConfigError(f"agent {str(path)!r}: policy class from {module!r} is none of MaskablePPO, PPO, DQN")


def saved_spaces(path: str | Path) -> tuple[spaces.Space, spaces.Space]:
    """``(observation_space, action_space)`` a saved agent was trained with (a ``.zip`` or a run
    folder), read without loading its networks.

    Raises:
        ConfigError: no such file, not a file SB3 saved, or one without readable spaces.
    """
    from stable_baselines3.common.save_util import json_to_data
    from stable_baselines3.common.vec_env.patch_gym import _convert_space

    p = resolve_model_path(path)
    data = _saved_data(p)
    entries = {k: data[k] for k in ("observation_space", "action_space") if k in data}
    try:  # cloudpickled spaces of an untrusted file: any failure means it is not readable here
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = {k: _convert_space(v) for k, v in json_to_data(json.dumps(entries)).items()}
    except Exception as exc:
        raise ConfigError(f"agent {str(p)!r}: its saved spaces do not load ({type(exc).__name__}: {exc})") from None
    obs, act = loaded.get("observation_space"), loaded.get("action_space")
    if not isinstance(obs, spaces.Space) or not isinstance(act, spaces.Space):
        raise ConfigError(
            f"agent {str(p)!r} is not a model saved by ctgym train / SB3 (no readable observation and action spaces)"
        )
    return obs, act


def space_overrides(path: str | Path) -> dict[str, bool]:
    """The env config overrides that give a saved agent the observation and actions it was
    trained on (``{"env.coarse_recon_obs": ..., "env.distance_obs": ..., "env.stop_action": ...}``),
    read from its saved spaces: the stop action where it acts in one more action than its
    observation has pixels.

    Raises:
        ConfigError: not a file SB3 saved.
    """
    from ctgym.observation import OPTIONAL_KEYS

    saved_algorithm(resolve_model_path(path))  # a named error for a file SB3 did not save
    obs, act = saved_spaces(path)
    keys = set(getattr(obs, "spaces", {}))
    out = {config_key: key in keys for key, config_key in OPTIONAL_KEYS.items()}
    out["env.stop_action"] = _has_stop(obs, act)
    return out


def _has_stop(obs, act) -> bool:
    """Whether a Dict observation's ``action_mask`` and a Discrete action space say the stop action."""
    mask = getattr(obs, "spaces", {}).get("action_mask")
    return mask is not None and isinstance(act, spaces.Discrete) and int(act.n) == int(np.prod(mask.shape)) + 1


def check_agent_spaces(path: str | Path, config, *, what: str = "agent") -> None:
    """Refuse a saved agent whose spaces are not those of ``ctgym/RoboticCT-v0`` under ``config``
    (``ctgym.observation.env_spaces``), before any episode: the message names the difference and
    the env config the agent was trained on, where its run folder's ``train.yaml`` says.

    Raises:
        ConfigError: the spaces differ, or the file is not an agent SB3 saved.
    """
    from ctgym.observation import OPTIONAL_KEYS, env_spaces

    obs, act = saved_spaces(path)
    want_obs, want_act = env_spaces(config)
    if obs == want_obs and act == want_act:
        return
    trained = trained_env_config(path)
    origin = f" (trained on env config {trained!r})" if trained is not None else ""
    here = f"config {config.name!r}"
    if not isinstance(obs, spaces.Dict) or not isinstance(act, spaces.Discrete):
        problem = f"it observes {obs} and acts in {act}, not ctgym's Dict observation and Discrete pixels"
    elif act.n != want_act.n:
        problem = f"it chooses among {_actions(act.n)} where {here} has {_actions(want_act.n)}"
    else:
        added = sorted(set(want_obs.spaces) - set(obs.spaces))
        dropped = sorted(set(obs.spaces) - set(want_obs.spaces))
        parts = [f"{here} adds {k!r} ({OPTIONAL_KEYS.get(k, k)}: true), which it never observed" for k in added]
        parts += [f"it observes {k!r}, which {here} leaves out ({OPTIONAL_KEYS.get(k, k)}: false)" for k in dropped]
        problem = "; ".join(parts) or f"its observation space {obs} is not {here}'s {want_obs}"
    raise ConfigError(f"{what} {str(path)!r}{origin} does not fit the env: {problem}")


def _actions(n: int) -> str:
    """``n`` actions in words: the pixels and their loop_nside, and whether the stop action is one."""
    for npix, stop in ((n, ", no stop action"), (n - 1, " and the stop action (env.stop_action: true)")):
        nside = round((npix / 12) ** 0.5)
        if npix > 0 and 12 * nside**2 == npix:  # 12 divides npix, so only one of the two can match
            return f"{npix} pixels (loop_nside {nside}){stop}"
    return f"{n} actions"


def run_folder(path: str | Path) -> Path | None:
    """The ``ctgym train`` folder a saved model belongs to (its ``model.zip``, ``best/`` or
    ``checkpoints/``, the folder itself), or None."""
    p = Path(path)
    if p.is_dir():
        return p if (p / "train.yaml").is_file() else None
    if (p.parent / "train.yaml").is_file():
        return p.parent
    if p.parent.name in ("best", "checkpoints") and (p.parent.parent / "train.yaml").is_file():
        return p.parent.parent
    return None


def trained_env_config(path: str | Path) -> str | None:
    """The env config (``env.config`` of ``train.yaml``) a saved model was trained on, where its
    run folder says; None otherwise."""
    import yaml

    folder = run_folder(path)
    if folder is None:
        return None
    try:
        data = yaml.safe_load((folder / "train.yaml").read_text())
        return str(data["env"]["config"])
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None


def resolve_model_path(path: str | Path) -> Path:
    """The ``.zip`` a model path names: the file, or a ``ctgym train`` folder's ``model.zip``.

    Raises:
        ConfigError: an empty path, or no such file.
    """
    if not str(path).strip():
        raise ConfigError("agent path is empty; name a .zip saved by ctgym train, or its run folder")
    p = Path(path)
    if p.is_dir():
        p = p / "model.zip"
    if not p.is_file():
        raise ConfigError(f"agent {str(path)!r}: no such model file (a .zip, or a ctgym train folder with model.zip)")
    return p


class MaskedAgent:
    """A trained model answering ``predict(observation, ...)`` with valid pixels only.

    Args:
        model: a ``MaskablePPO``, ``PPO`` or ``DQN``.
        path: where it was loaded from, for reports.
    """

    def __init__(self, model, path: str | Path | None = None):
        from sb3_contrib import MaskablePPO
        from stable_baselines3 import DQN, PPO

        if isinstance(model, MaskablePPO):
            self.algorithm = "maskable_ppo"
        elif isinstance(model, PPO):
            self.algorithm = "ppo"
        elif isinstance(model, DQN):
            self.algorithm = "dqn"
        else:
            raise ConfigError(f"MaskedAgent takes a MaskablePPO, PPO or DQN, got {type(model).__name__}")
        self.model = model
        self.path = None if path is None else str(path)
        self.sha256: str | None = None  # of the file it was loaded from
        self._rng = np.random.default_rng(model.seed)
        self.stop = _has_stop(model.observation_space, model.action_space)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> MaskedAgent:
        """Load a ``.zip`` written by ``ctgym train`` (or a training folder: its ``model.zip``)."""
        p = resolve_model_path(path)
        cls_ = algorithm_class(saved_algorithm(p))
        obs, act = saved_spaces(p)
        if not (isinstance(obs, spaces.Dict) and "action_mask" in obs.spaces and isinstance(act, spaces.Discrete)):
            raise ConfigError(
                f"agent {str(p)!r} observes {obs} and acts in {act}: not an agent of ctgym/RoboticCT-v0 "
                "(a Dict observation with an action_mask, one Discrete action a pixel)"
            )
        data = p.read_bytes()  # hashed and loaded from the same bytes, so the hash is the played model's
        try:  # a file that passes the checks above and still does not load is a forged or torn one
            model = cls_.load(io.BytesIO(data), device=device)
        except (KeyError, ValueError, RuntimeError, TypeError, AttributeError, EOFError, pickle.UnpicklingError) as exc:
            raise ConfigError(
                f"agent {str(p)!r} does not load as a {cls_.__name__} ({type(exc).__name__}: {exc}); "
                "is it a model saved by ctgym train?"
            ) from None
        agent = cls(model, p)
        agent.sha256 = hashlib.sha256(data).hexdigest()
        return agent

    @property
    def description(self) -> dict[str, Any]:
        """Algorithm, path and trained steps, for reports."""
        return {
            "algorithm": ALGORITHM_CLASSES[self.algorithm],
            "path": self.path,
            "num_timesteps": int(self.model.num_timesteps),
        }

    def params(self) -> dict[str, Any]:
        """What identifies the model that plays (JSON-able), for reports: its algorithm, trained
        steps and the SHA-256 of the file it was loaded from (``None`` when not loaded from one)."""
        return {
            "algorithm": ALGORITHM_CLASSES[self.algorithm],
            "num_timesteps": int(self.model.num_timesteps),
            "sha256": self.sha256,
        }

    def predict(
        self,
        observation,
        state=None,
        episode_start=None,
        deterministic: bool = False,
        action_masks: np.ndarray | None = None,
    ):
        """``(action, state)``: an int action for one observation, an ``(n,)`` array for a batch.

        ``action_masks`` (``(n_actions,)`` or ``(n, n_actions)`` bool, as the env's
        ``action_masks()``) defaults to the observation's ``action_mask``, with the stop action
        appended (always valid) for an agent trained with it.
        """
        if action_masks is None:
            masks = np.asarray(observation["action_mask"]) > 0.5
            if self.stop:
                masks = np.concatenate([masks, np.ones((*masks.shape[:-1], 1), dtype=bool)], axis=-1)
        else:
            masks = np.asarray(action_masks) > 0.5
        if self.algorithm == "maskable_ppo":
            action, state = self.model.predict(
                observation, state=state, episode_start=episode_start, deterministic=deterministic, action_masks=masks
            )
        else:
            action = self._masked_choice(observation, masks, deterministic)
        if masks.ndim == 1:
            action = np.asarray(action).reshape(-1)[0]
            assert masks[int(action)], "a masked pixel was chosen"
            return int(action), state
        return np.asarray(action, dtype=np.int64).reshape(-1), state

    def observe(self, info) -> None:
        """Nothing: a trained agent acts on the observation alone (the drivers call this as they
        call ``ctgym.baselines.Policy.observe``, after ``reset`` and each ``step``)."""

    def _masked_choice(self, observation, masks: np.ndarray, deterministic: bool) -> np.ndarray:
        policy = self.model.policy
        obs_t, _ = policy.obs_to_tensor(observation)
        with torch.no_grad():
            if self.algorithm == "dqn":
                scores = policy.q_net(obs_t)
            else:
                scores = policy.get_distribution(obs_t).distribution.logits
        scores = scores.cpu().numpy().astype(np.float64).reshape(-1, masks.shape[-1])
        masks2 = masks.reshape(scores.shape)
        if not masks2.any(axis=1).all():
            raise ValueError("an action mask has no valid pixel")
        scores = np.where(masks2, scores, -np.inf)
        if deterministic or self.algorithm == "dqn":
            return scores.argmax(axis=1)
        p = np.exp(scores - scores.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        return np.array([self._rng.choice(p.shape[1], p=row) for row in p])


class MaskedModelProxy:
    """The training model seen by ``MaskableEvalCallback``: every attribute is the model's,
    ``predict`` is a ``MaskedAgent``'s (for PPO and DQN, which take no ``action_masks``)."""

    def __init__(self, model):
        self._model = model
        self._agent = MaskedAgent(model)

    def predict(self, *args, **kwargs):
        return self._agent.predict(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._model, name)
