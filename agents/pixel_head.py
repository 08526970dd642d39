"""A policy that scores every pixel of the sphere from what it sees there (``policy.head: pixel``).

The pooled head (``SphereConvExtractor`` and SB3's MLP) maps the mean and max of the sphere
features to one logit per pixel through a dense layer: what it knows of a pixel's own score is
lost in the pooling, so it can learn which pixels to prefer, not to prefer the pixels whose
score is low. This head keeps the sphere convolutions' features per pixel and computes each
pixel's logit from its own features and the global ones with one MLP shared by all pixels
(a 1x1 convolution over the sphere), so a rule like the paper's sampler ("the lower a pixel's
score, the likelier") is one set of weights, whatever the pixel. The value is an MLP of the
global features. With the env's stop action (``Discrete(npix + 1)``) its logit, the last, is an
MLP of the global features too: stopping is a decision about the whole scan, not about a pixel.

Features (``SpherePixelExtractor``): ``(B, C * npix + G)``, the per-pixel features ``(B, C,
npix)`` flattened, then the ``G = 2 C + scalars`` global ones; SB3's ``MlpExtractor`` is the
identity (``net_arch=[]``) and ``head_arch`` gives the hidden sizes of the two heads.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from ctgym.agents.features import SphereConvExtractor
from sb3_contrib.common.maskable.policies import MaskableMultiInputActorCriticPolicy
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from torch import nn

from ctgym.errors import ConfigError

__all__ = ["MaskablePixelPolicy", "PixelLogits", "PixelPolicy", "SpherePixelExtractor"]


class SpherePixelExtractor(SphereConvExtractor):
    """``SphereConvExtractor`` that also returns the per-pixel features (see the module docstring)."""

    def __init__(self, observation_space, channels: int = 32, layers: int = 2):
        super().__init__(observation_space, channels=channels, layers=layers)
        self.channels = int(channels)
        self.npix = int(observation_space["score"].shape[0])
        self.global_dim = self._features_dim
        self._features_dim = self.channels * self.npix + self.global_dim

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.pixel_features(observations)  # (B, C, npix)
        return torch.cat([x.flatten(1), self.global_features(x, observations)], dim=1)


def _mlp(sizes: list[int], activation: type[nn.Module], out_gain: float) -> nn.Sequential:
    """Linear layers of ``sizes`` with ``activation`` between them, orthogonally initialised
    (hidden gain sqrt 2, last ``out_gain``, zero biases), as SB3 initialises its heads."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        linear = nn.Linear(a, b)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, gain=out_gain if last else np.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(activation())
    return nn.Sequential(*layers)


class PixelLogits(nn.Module):
    """``(B, C * npix + G)`` features -> ``(B, npix)`` logits, one MLP over ``[own C, global G]`` per
    pixel; with ``stop``, ``(B, npix + 1)``, the stop action's logit last, an MLP of the global ``G``."""

    def __init__(
        self,
        channels: int,
        npix: int,
        global_dim: int,
        hidden: list[int],
        activation: type[nn.Module],
        stop: bool = False,
    ):
        super().__init__()
        self.channels, self.npix = channels, npix
        self.mlp = _mlp([channels + global_dim, *hidden, 1], activation, out_gain=0.01)
        self.stop_mlp = _mlp([global_dim, *hidden, 1], activation, out_gain=0.01) if stop else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b = features.shape[0]
        split = self.channels * self.npix
        own = features[:, :split].reshape(b, self.channels, self.npix).transpose(1, 2)  # (B, npix, C)
        shared = features[:, split:].unsqueeze(1).expand(b, self.npix, -1)  # (B, npix, G)
        logits = self.mlp(torch.cat([own, shared], dim=2)).squeeze(2)
        if self.stop_mlp is None:
            return logits
        return torch.cat([logits, self.stop_mlp(features[:, split:])], dim=1)


class GlobalValue(nn.Module):
    """``(B, C * npix + G)`` features -> ``(B, 1)`` value, an MLP of the global ``G``."""

    def __init__(self, split: int, global_dim: int, hidden: list[int], activation: type[nn.Module]):
        super().__init__()
        self.split = split
        self.mlp = _mlp([global_dim, *hidden, 1], activation, out_gain=1.0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(features[:, self.split :])


class _PixelHeads:
    """Replaces the policy's dense action and value layers by ``PixelLogits`` and ``GlobalValue``."""

    def __init__(self, *args, head_arch: list[int] | tuple[int, ...] = (64,), **kwargs):
        self.head_arch = [int(h) for h in head_arch]
        kwargs["net_arch"] = []  # the MlpExtractor passes the features through
        kwargs.setdefault("features_extractor_class", SpherePixelExtractor)
        if not issubclass(kwargs["features_extractor_class"], SpherePixelExtractor):
            raise ConfigError("the pixel head needs the SpherePixelExtractor features extractor")
        super().__init__(*args, **kwargs)

    def _get_constructor_parameters(self) -> dict:
        return {**super()._get_constructor_parameters(), "head_arch": self.head_arch}

    def _build(self, lr_schedule) -> None:
        self._build_mlp_extractor()
        ext = self.features_extractor
        n = int(self.action_space.n)
        if n not in (ext.npix, ext.npix + 1):
            raise ConfigError(
                f"the pixel head acts on {ext.npix} pixels (and the stop action: {ext.npix + 1}), not on {n} actions"
            )
        self.action_net = PixelLogits(
            ext.channels, ext.npix, ext.global_dim, self.head_arch, self.activation_fn, stop=n == ext.npix + 1
        )
        self.value_net = GlobalValue(ext.channels * ext.npix, ext.global_dim, self.head_arch, self.activation_fn)
        if self.ortho_init:  # the heads initialise themselves; the extractor as SB3 does
            self.features_extractor.apply(lambda m: self.init_weights(m, gain=np.sqrt(2)))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)


class MaskablePixelPolicy(_PixelHeads, MaskableMultiInputActorCriticPolicy):
    """``MaskablePPO``'s policy with the pixel head."""

    ctgym_algorithm = "maskable_ppo"  # saved with the class: read by ``saved_algorithm``


class PixelPolicy(_PixelHeads, MultiInputActorCriticPolicy):
    """``PPO``'s policy with the pixel head."""

    ctgym_algorithm = "ppo"
