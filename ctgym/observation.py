"""The observation every policy sees: float32 maps over the dense HEALPix sphere (RING order).

| key | shape | meaning |
| --- | --- | --- |
| ``score`` | (npix,) | absorption score / the largest known score, in [0, 1]; 0 where unknown |
| ``score_known`` | (npix,) | 1 where a score is defined |
| ``attempted`` | (npix,) | 1 where a pose was tried (any outcome) |
| ``acquired`` | (npix,) | 1 where an image was acquired and calibrated |
| ``failed`` | (npix,) | 1 after a hardware or calibration failure |
| ``unreachable`` | (npix,) | 1 where the arm could not reach, or under an unreachable scout pixel |
| ``action_mask`` | (npix,) | 1 where a pixel is a valid action (not attempted, not unreachable); no stop action |
| ``budget_used`` | (1,) | images in the pool / budget, in [0, 1] |
| ``time_used`` | (1,) | measurement time so far, hours (clipped at ``MAX_HOURS``) |
| ``recon`` (optional) | (8, 8, 8) | the loop reconstruction average-pooled, / its maximum, clipped to [0, 1] |
| ``distance`` (optional) | (npix,) | angle from the arm's viewing direction to the pixel centre, / pi, in [0, 1] |

``distance`` (``env.distance_obs``) says where the arm stands, which the maps do not: the motion
to a pixel, and so the reward's motion term, grows with it.

Nothing undefined reaches an observation: unknown scores are 0 with ``score_known`` 0.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces

from ctgym.sphere import OBSERVATION_MAP_KEYS as PIXEL_KEYS

__all__ = [
    "OPTIONAL_KEYS",
    "OPTIONAL_PIXEL_KEYS",
    "PIXEL_KEYS",
    "RECON_SUMMARY_SHAPE",
    "build_observation",
    "env_spaces",
    "observation_space",
]

OPTIONAL_KEYS = {"recon": "env.coarse_recon_obs", "distance": "env.distance_obs"}
"""The keys an env adds to the observation on request, and the config key that adds each."""
OPTIONAL_PIXEL_KEYS = ("distance",)
"""Those of ``OPTIONAL_KEYS`` that are per-pixel maps (after ``PIXEL_KEYS``)."""

RECON_SUMMARY_SHAPE = (8, 8, 8)
MAX_HOURS = 1000.0  # a finite bound for the time channel (gymnasium warns on infinite boxes)


def observation_space(npix: int, with_recon: bool = False, with_distance: bool = False) -> spaces.Dict:
    """The ``Dict`` space of ``build_observation`` for a dense sphere of ``npix`` pixels."""
    items = {k: spaces.Box(0.0, 1.0, (npix,), np.float32) for k in PIXEL_KEYS}
    if with_distance:
        items["distance"] = spaces.Box(0.0, 1.0, (npix,), np.float32)
    items["budget_used"] = spaces.Box(0.0, 1.0, (1,), np.float32)
    items["time_used"] = spaces.Box(0.0, MAX_HOURS, (1,), np.float32)
    if with_recon:
        items["recon"] = spaces.Box(0.0, 1.0, RECON_SUMMARY_SHAPE, np.float32)
    return spaces.Dict(items)


def env_spaces(config) -> tuple[spaces.Dict, spaces.Discrete]:
    """``(observation_space, action_space)`` of ``ctgym/RoboticCT-v0`` under a ``Config``: the
    observation of its dense sphere (``12 loop_nside^2`` pixels) and its optional keys, one action a
    pixel, and with ``env.stop_action`` one more, ``npix``, the stop action."""
    npix = 12 * config.sphere.loop_nside**2
    env = config.env
    return observation_space(npix, env.coarse_recon_obs, env.distance_obs), spaces.Discrete(npix + env.stop_action)


def build_observation(
    session, budget: int, with_recon: bool = False, with_distance: bool = False
) -> dict[str, np.ndarray]:
    """The observation of an ``AcquisitionSession`` after its scout scan."""
    obs = session.dense.observation()  # the per-pixel maps, float32 (npix,)
    obs.update(
        {
            "budget_used": np.array([min(1.0, session.n_acquired / budget)], np.float32),
            "time_used": np.array([min(MAX_HOURS, session.measurement_time_s / 3600.0)], np.float32),
        }
    )
    if with_recon:
        obs["recon"] = _recon_summary(session.volume)
    if with_distance:
        cos = session.dense.directions() @ session.arm_direction()
        obs["distance"] = (np.arccos(np.clip(cos, -1.0, 1.0)) / np.pi).astype(np.float32)
    return obs


def _recon_summary(volume) -> np.ndarray:
    if volume is None:
        return np.zeros(RECON_SUMMARY_SHAPE, np.float32)
    pooled = torch.nn.functional.adaptive_avg_pool3d(volume[None, None].float(), RECON_SUMMARY_SHAPE)[0, 0]
    top = float(pooled.max())
    out = (pooled / top).clamp(0, 1) if top > 0 else torch.zeros_like(pooled)
    return out.cpu().numpy().astype(np.float32)
