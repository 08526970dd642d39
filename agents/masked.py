"""A trained SB3 model behind the baselines' ``predict``, which always passes the action mask.

``MaskablePPO`` (sb3-contrib) gets the mask as ``action_masks``. ``PPO`` and ``DQN``
(Stable-Baselines3) know no masks, so their choice is made here: the masked argmax of the
policy's logits (PPO, deterministic) or of the Q-values (DQN), or a draw from the policy's
distribution renormalised over the valid pixels (PPO, stochastic; in float64, so thousands of
masked pixels lose no probability to rounding). DQN's stochastic ``predict`` is its greedy one
(epsilon exploration belongs to training). No masked pixel is ever returned.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctgym.errors import ConfigError

__all__ = ["ALGORITHM_CLASSES", "MaskedAgent", "algorithm_class", "observation_overrides", "saved_algorithm"]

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


def saved_algorithm(path: str | Path) -> str:
    """The algorithm name of an SB3 ``.zip`` (read from its policy class, without loading it).

    Raises:
        ConfigError: not a file SB3 saved, or a policy of another algorithm.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ConfigError(f"agent {str(path)!r} is not a model saved by ctgym train / SB3 ({exc})") from None
    policy_class = data.get("policy_class", {})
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


def observation_overrides(path: str | Path) -> dict[str, bool]:
    """The env config overrides that give a saved agent the observation it was trained on
    (``{"env.coarse_recon_obs": ..., "env.distance_obs": ...}``), read from its saved space.

    Raises:
        ConfigError: not a file SB3 saved.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    from ctgym.observation import OPTIONAL_KEYS

    p = _resolve(path)
    saved_algorithm(p)  # a named error for a file SB3 did not save
    data, _, _ = load_from_zip_file(p, load_data=True, device="cpu")
    keys = set(getattr(data.get("observation_space"), "spaces", {}))
    return {config_key: key in keys for key, config_key in OPTIONAL_KEYS.items()}


def _resolve(path: str | Path) -> Path:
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

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> MaskedAgent:
        """Load a ``.zip`` written by ``ctgym train`` (or a training folder: its ``model.zip``)."""
        p = _resolve(path)
        algorithm = saved_algorithm(p)
        data = p.read_bytes()  # hashed and loaded from the same bytes, so the hash is the played model's
        model = algorithm_class(algorithm).load(io.BytesIO(data), device=device)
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

    def check_spaces(self, observation_space, action_space) -> None:
        """Raise ``ConfigError`` unless the model was trained on these spaces (an env's): the same
        observation keys and shapes, and the same number of actions."""

        def shapes(space):
            if isinstance(getattr(space, "spaces", None), dict):
                return {k: tuple(v.shape) for k, v in space.spaces.items()}
            return f"{type(space).__name__}{tuple(getattr(space, 'shape', None) or ())}"

        saved, expected = shapes(self.model.observation_space), shapes(observation_space)
        n_saved, n_expected = getattr(self.model.action_space, "n", None), getattr(action_space, "n", None)
        if saved != expected or n_saved != n_expected:
            raise ConfigError(
                f"agent {self.path!r} was trained on another environment (observation {saved}, {n_saved} actions) "
                f"than this config gives (observation {expected}, {n_expected} actions): a model of another config, "
                "or not saved by ctgym train"
            )

    def predict(
        self,
        observation,
        state=None,
        episode_start=None,
        deterministic: bool = False,
        action_masks: np.ndarray | None = None,
    ):
        """``(action, state)``: an int pixel for one observation, an ``(n,)`` array for a batch.

        ``action_masks`` (``(npix,)`` or ``(n, npix)`` bool) defaults to the observation's
        ``action_mask``.
        """
        masks = np.asarray(observation["action_mask"] if action_masks is None else action_masks) > 0.5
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
