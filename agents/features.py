"""Feature extractors for observations that live on a HEALPix sphere.

``SphereConvExtractor`` treats the per-pixel channels of the observation as a signal on the
sphere and applies graph convolutions over each pixel and its 8 HEALPix neighbours
(``healpy.get_all_neighbours``; a missing neighbour, returned as -1 by healpy, is replaced by
the pixel itself so it can never read the last pixel), then pools globally (mean and max over
pixels) and concatenates the scalar inputs.
"""

from __future__ import annotations

import gymnasium as gym
import healpy as hp
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from ctgym.observation import OPTIONAL_PIXEL_KEYS, PIXEL_KEYS

__all__ = ["SphereConv", "SphereConvExtractor", "neighbour_table"]


def neighbour_table(nside: int) -> np.ndarray:
    """``(npix, 9)`` int64: each RING pixel followed by its 8 neighbours (self where missing)."""
    npix = hp.nside2npix(nside)
    pix = np.arange(npix)
    neigh = hp.get_all_neighbours(nside, pix, nest=False).T  # (npix, 8), -1 where missing
    neigh = np.where(neigh < 0, pix[:, None], neigh)
    return np.concatenate([pix[:, None], neigh], axis=1).astype(np.int64)


class SphereConv(nn.Module):
    """One graph convolution over a pixel's 3x3 HEALPix neighbourhood: ``(B, C, npix) -> (B, out, npix)``."""

    def __init__(self, table: torch.Tensor, in_channels: int, out_channels: int):
        super().__init__()
        self.register_buffer("table", table, persistent=False)
        self.linear = nn.Linear(in_channels * table.shape[1], out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, _ = x.shape
        gathered = x[:, :, self.table]  # (B, C, npix, 9)
        gathered = gathered.permute(0, 2, 1, 3).reshape(b, self.table.shape[0], c * self.table.shape[1])
        return self.linear(gathered).permute(0, 2, 1)  # (B, out, npix)


class SphereConvExtractor(BaseFeaturesExtractor):
    """SB3 features extractor for ``ctgym`` observations.

    Args:
        observation_space: the env's ``Dict`` space (``ctgym.observation.observation_space``).
        channels: hidden channels of the sphere convolutions.
        layers: number of sphere convolutions.
    """

    def __init__(self, observation_space: gym.spaces.Dict, channels: int = 32, layers: int = 2):
        npix = observation_space["score"].shape[0]
        nside = hp.npix2nside(npix)
        # the per-pixel maps the space has (the optional ones only when the env adds them, so
        # agents trained without them keep their input channels)
        pixel_keys = [k for k in (*PIXEL_KEYS, *OPTIONAL_PIXEL_KEYS) if k in observation_space.spaces]
        scalar_keys = [k for k in observation_space.spaces if k not in pixel_keys]
        n_scalar = int(sum(np.prod(observation_space[k].shape) for k in scalar_keys))
        super().__init__(observation_space, features_dim=2 * channels + n_scalar)
        table = torch.as_tensor(neighbour_table(nside))
        convs = []
        in_ch = len(pixel_keys)
        for _ in range(layers):
            convs.append(SphereConv(table, in_ch, channels))
            in_ch = channels
        self.convs = nn.ModuleList(convs)
        self.pixel_keys = pixel_keys
        self.scalar_keys = scalar_keys

    def pixel_features(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, channels, npix)``: the last sphere convolution's features of every pixel."""
        x = torch.stack([observations[k] for k in self.pixel_keys], dim=1)  # (B, C, npix)
        for conv in self.convs:
            x = torch.relu(conv(x))
        return x

    def global_features(self, x: torch.Tensor, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, 2 channels + scalars)``: mean and max of ``pixel_features`` over the sphere, and the scalar inputs."""
        pooled = torch.cat([x.mean(dim=2), x.amax(dim=2)], dim=1)  # (B, 2 * channels)
        scalars = [observations[k].flatten(1) for k in self.scalar_keys]
        return torch.cat([pooled, *scalars], dim=1)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.global_features(self.pixel_features(observations), observations)
