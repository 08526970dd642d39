"""Figures: the Mollweide score map with the acquired poses, and orthogonal slices.

Matplotlib runs on its Agg backend; nothing here opens a window.
"""

from __future__ import annotations

from pathlib import Path

import healpy as hp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from ctgym.sphere import Outcome

__all__ = ["episode_frame", "mollweide_image", "slices_figure", "trajectory_figure"]


def mollweide_image(values: np.ndarray, xsize: int = 400) -> np.ndarray:
    """``(xsize/2, xsize)`` Mollweide projection of a RING map; NaN outside the ellipse or unknown."""
    nside = hp.npix2nside(values.size)
    proj = hp.projector.MollweideProj(xsize=xsize)
    return proj.projmap(np.asarray(values, float), lambda x, y, z: hp.vec2pix(nside, x, y, z, nest=False))


def _directions_lonlat(dense, outcome: Outcome) -> tuple[np.ndarray, np.ndarray]:
    pix = np.flatnonzero(dense.outcome == outcome)
    theta, phi = hp.pix2ang(dense.nside, pix, nest=False)
    return np.degrees(phi), 90.0 - np.degrees(theta)


def _draw_map(ax, session, title: str) -> None:
    dense = session.dense
    img = mollweide_image(dense.scores)
    im = ax.imshow(img, origin="lower", cmap="viridis", interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    plt.colorbar(im, ax=ax, orientation="horizontal", fraction=0.05, pad=0.02, label="L0 absorption score")
    proj = hp.projector.MollweideProj(xsize=img.shape[1])
    for outcome, style in (
        (Outcome.ACQUIRED, {"c": "red", "s": 6}),
        (Outcome.UNREACHABLE, {"c": "k", "s": 3, "marker": "x"}),
    ):
        lon, lat = _directions_lonlat(dense, outcome)
        if lon.size:
            x, y = proj.ang2xy(lon, lat, lonlat=True)
            i, j = proj.xy2ij(x, y)
            ax.scatter(j, i, **style)


def _slices(volume: np.ndarray):
    nz, ny, nx = volume.shape
    return {"XY (z mid)": volume[nz // 2], "XZ (y mid)": volume[:, ny // 2, :], "YZ (x mid)": volume[:, :, nx // 2]}


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def trajectory_figure(session, path: Path) -> None:
    """Mollweide map of the dense sphere coloured by score, acquired poses red, unreachable x."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    n = int((session.dense.outcome == Outcome.ACQUIRED).sum())
    _draw_map(ax, session, f"{session.sample.name}: {n} poses acquired on the dense sphere")
    _save(fig, path)


def slices_figure(volume, path: Path, title: str = "") -> None:
    """Three orthogonal central slices of a ``(nz, ny, nx)`` volume."""
    vol = volume.detach().cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.6))
    vmax = float(np.percentile(vol, 99.9)) or 1.0
    for ax, (name, img) in zip(axes, _slices(vol).items(), strict=True):
        ax.imshow(img, cmap="gray", vmin=0, vmax=vmax, origin="lower")
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    _save(fig, path)


def episode_frame(session, robot_view: np.ndarray | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8: the score map with acquired poses beside a slice of the loop
    reconstruction, and ``robot_view`` ``(h, w, 3)`` uint8 (the cell, rendered) beside them if given."""
    ratios = [2, 1] + ([1.3] if robot_view is not None else [])
    fig, axes = plt.subplots(
        1, len(ratios), figsize=(8 + 3.5 * (robot_view is not None), 3.2), gridspec_kw={"width_ratios": ratios}
    )
    ax_map, ax_slice = axes[0], axes[1]
    _draw_map(ax_map, session, f"{session.n_acquired} images")
    if session.volume is not None:
        vol = session.volume.detach().cpu().numpy()
        ax_slice.imshow(vol[:, :, vol.shape[2] // 2], cmap="gray", origin="lower")
    ax_slice.set_title("loop reconstruction, YZ", fontsize=9)
    ax_slice.axis("off")
    if robot_view is not None:
        axes[2].imshow(robot_view)
        axes[2].set_title("robot", fontsize=9)
        axes[2].axis("off")
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame
