"""Figures: the Mollweide score map with the acquired poses, orthogonal slices, the picture of
an episode, and the benchmark's figures (trajectories side by side, slices with their line
profiles, the sweep grid, the paired changes against the sampler, the anytime curves).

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

__all__ = [
    "anytime_figure",
    "episode_figure",
    "episode_frame",
    "mollweide_image",
    "paired_changes_figure",
    "profiles_figure",
    "slices_figure",
    "sweep_figure",
    "trajectories_figure",
    "trajectory_figure",
]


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


def _episode_figure(session, robot_view=None, volume=None, note: str = ""):
    """The score map with acquired poses beside the YZ slice of ``volume`` (default the loop
    reconstruction) and ``robot_view`` ``(h, w, 3)`` uint8 (the cell, rendered) if given;
    ``note`` a line under the panels."""
    ratios = [2, 1] + ([1.3] if robot_view is not None else [])
    fig, axes = plt.subplots(
        1, len(ratios), figsize=(8 + 3.5 * (robot_view is not None), 3.2), gridspec_kw={"width_ratios": ratios}
    )
    ax_map, ax_slice = axes[0], axes[1]
    _draw_map(ax_map, session, f"{session.n_acquired} images acquired (red), unreachable (x)")
    final = volume is not None
    volume = volume if final else session.volume
    if volume is not None:
        vol = volume.detach().cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)
        ax_slice.imshow(vol[:, :, vol.shape[2] // 2], cmap="gray", origin="lower")
    ax_slice.set_title(f"{'final' if final else 'loop'} reconstruction, YZ", fontsize=9)
    ax_slice.axis("off")
    if robot_view is not None:
        axes[2].imshow(robot_view)
        axes[2].set_title("robot", fontsize=9)
        axes[2].axis("off")
    if note:
        import textwrap

        fig.text(0.5, -0.07, textwrap.fill(note, 140), ha="center", va="top", fontsize=7)
    return fig


def episode_frame(session, robot_view: np.ndarray | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8: the score map with acquired poses beside a slice of the loop
    reconstruction, and ``robot_view`` ``(h, w, 3)`` uint8 (the cell, rendered) beside them if given."""
    fig = _episode_figure(session, robot_view)
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame


def episode_figure(session, volume, path: Path, robot_view: np.ndarray | None = None, note: str = "") -> None:
    """The picture of a finished episode: the score map with the acquired poses, the YZ slice of
    the final reconstruction ``volume`` ``(nz, ny, nx)``, the arm ``robot_view`` where it was
    rendered, and ``note`` (why it was not) under them."""
    _save(_episode_figure(session, robot_view, volume, note), path)


# ---------------------------------------------------------------------- benchmark figures
_TRAJECTORY_COLOURS = ("0.7", "0.93", "tab:blue", "tab:red", "0.3")
"""Pixel classes of a trajectory map: known unreachable, untouched, scout image, loop image, failed."""


def _trajectory_map(trajectory: dict) -> np.ndarray:
    """``(npix,)`` class per dense pixel (0 unreachable .. 4 failed) of a benchmark record's trajectory."""
    values = np.ones(hp.nside2npix(int(trajectory["nside"])))
    values[np.asarray(trajectory["unreachable"], dtype=np.int64)] = 0
    values[np.asarray(trajectory["failed"], dtype=np.int64)] = 4
    values[np.asarray(trajectory["scout"], dtype=np.int64)] = 2
    values[np.asarray(trajectory["loop"], dtype=np.int64)] = 3
    return values


def _draw_trajectory(ax, trajectory: dict, title: str) -> None:
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(_TRAJECTORY_COLOURS).with_extremes(bad="none")
    img = mollweide_image(_trajectory_map(trajectory))
    ax.imshow(img, origin="lower", cmap=cmap, vmin=-0.5, vmax=4.5, interpolation="nearest")
    ax.set_title(f"{title}\n{len(trajectory['scout'])} scout + {len(trajectory['loop'])} loop images", fontsize=8)
    ax.axis("off")


def _legend(fig) -> None:
    from matplotlib.patches import Patch

    labels = ("unreachable", "not attempted", "scout image", "loop image", "failed")
    handles = [
        Patch(facecolor=c, edgecolor="0.5", label=lab) for c, lab in zip(_TRAJECTORY_COLOURS, labels, strict=True)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False)


def trajectories_figure(entries, path: Path, title: str = "") -> None:
    """Mollweide maps of the dense sphere side by side, one per ``(name, trajectory)`` entry
    (a benchmark record's ``trajectory``: ``nside`` and RING pixel lists ``scout``, ``loop``,
    ``failed``, ``unreachable``)."""
    n = len(entries)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows + 0.6), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (name, trajectory) in zip(axes.flat, entries, strict=False):
        _draw_trajectory(ax, trajectory, name)
    if title:
        fig.suptitle(title, fontsize=10)
    _legend(fig)
    _save(fig, path)


def sweep_figure(grid: dict, rows, cols, path: Path, title: str = "") -> None:
    """The paper's hyperparameter figure: trajectory maps on a ``len(rows) x len(cols)`` grid,
    ``grid[(r, s)]`` a benchmark record's trajectory (missing cells left blank)."""
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(4.0 * len(cols), 2.5 * len(rows) + 0.6), squeeze=False)
    for i, r in enumerate(rows):
        for j, s in enumerate(cols):
            ax = axes[i, j]
            if (r, s) in grid:
                _draw_trajectory(ax, grid[(r, s)], f"r = {r:g} deg, s = {s:g}")
            else:
                ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    _legend(fig)
    _save(fig, path)


def _sample_line(vol: np.ndarray, vol_geom, start: np.ndarray, end: np.ndarray, n: int = 200):
    """``(s mm, values)`` of ``vol`` sampled trilinearly along ``start -> end`` (``(x, y, z)`` mm)."""
    from scipy import ndimage

    t = np.linspace(0.0, 1.0, n)
    pts = start[None] + t[:, None] * (end - start)[None]  # (n, 3) x, y, z
    shape = np.asarray(vol_geom.shape, float)
    dz, dy, dx = vol_geom.voxel_size
    coords = np.stack([pts[:, 2] / dz, pts[:, 1] / dy, pts[:, 0] / dx]) + ((shape - 1) / 2)[:, None]
    return t * np.linalg.norm(end - start), ndimage.map_coordinates(vol.astype(np.float64), coords, order=1)


def profiles_figure(volumes, sample, vol_geom, path: Path) -> None:
    """Per ``(name, volume)`` a row: the slice holding ``sample.profiles`` (the plane
    their end points share: YZ, ZX or XY, through their mean), the profiles drawn on it, and
    the profiles' values plotted beside. Without profiles the central YZ slice alone."""
    profiles = [(np.asarray(a, float), np.asarray(b, float)) for a, b in sample.profiles]  # (x, y, z) mm
    pts = np.array([p for pair in profiles for p in pair]).reshape(-1, 3)  # (2k, 3) x, y, z
    axis = int(np.argmin(pts.std(0))) if len(pts) else 0  # the coordinate the profiles share
    level = float(pts[:, axis].mean()) if len(pts) else 0.0
    nz, ny, nx = vol_geom.shape
    dz, dy, dx = vol_geom.voxel_size
    # slice index along the array axis of `axis` (x -> 2, y -> 1, z -> 0), and the plot's (col, row) coordinates
    arr_axis = 2 - axis
    size = (dx, dy, dz)[axis]
    index = int(np.clip(round(level / size + (vol_geom.shape[arr_axis] - 1) / 2), 0, vol_geom.shape[arr_axis] - 1))
    plane = {0: ("y", "z", 1, 2), 1: ("x", "z", 0, 2), 2: ("x", "y", 0, 1)}[axis]
    extent_mm = {"x": nx * dx / 2, "y": ny * dy / 2, "z": nz * dz / 2}
    fig, axes = plt.subplots(len(volumes), 2, figsize=(8.5, 3.3 * len(volumes)), squeeze=False)
    vmax = max(float(np.percentile(v, 99.9)) for _, v in volumes) or 1.0
    colours = ("tab:red", "tab:green", "tab:orange", "tab:purple")
    for (name, vol), (ax_img, ax_plot) in zip(volumes, axes, strict=True):
        img = np.take(vol, index, axis=arr_axis)  # (rows, cols) with rows the slower plot axis
        u, w = plane[0], plane[1]
        ax_img.imshow(
            img,
            cmap="gray",
            vmin=0,
            vmax=vmax,
            origin="lower",
            extent=(-extent_mm[u], extent_mm[u], -extent_mm[w], extent_mm[w]),
        )
        ax_img.set_xlabel(f"{u} (mm)", fontsize=8)
        ax_img.set_ylabel(f"{w} (mm)", fontsize=8)
        ax_img.set_title(f"{name}: {u.upper()}{w.upper()} slice, {'xyz'[axis]} = {level:.1f} mm", fontsize=9)
        for k, (start, end) in enumerate(profiles):
            c = colours[k % len(colours)]
            ax_img.plot([start[plane[2]], end[plane[2]]], [start[plane[3]], end[plane[3]]], color=c, lw=1.2)
            s, values = _sample_line(vol, vol_geom, start, end)
            ax_plot.plot(s, values, color=c, label=f"profile {k + 1}")
        ax_plot.set_xlabel("distance along profile (mm)", fontsize=8)
        ax_plot.set_ylabel("attenuation (1/mm)", fontsize=8)
        if profiles:
            ax_plot.legend(fontsize=7)
        else:
            ax_plot.set_title("the sample defines no line profiles", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def paired_changes_figure(changes: dict, path: Path, title: str = "") -> None:
    """Per figure a panel: each policy's mean paired change against the reference (%) with its
    95 % interval as an error bar (none where only one sample pairs), and the zero line.
    ``changes[figure][policy] = (mean, half width or None)``, fractions (0.1 is +10 %); figures
    without a policy are left out."""
    panels = [(name, by_policy) for name, by_policy in changes.items() if by_policy]
    policies = list(dict.fromkeys(p for _, by_policy in panels for p in by_policy))
    cols = min(len(panels), 3)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, (0.5 + 0.32 * len(policies)) * rows + 0.8), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (name, by_policy) in zip(axes.flat, panels, strict=False):
        y = [policies.index(p) for p in by_policy]
        means = [100 * m for m, _ in by_policy.values()]
        halves = [np.nan if h is None else 100 * h for _, h in by_policy.values()]
        ax.axvline(0.0, color="0.4", lw=0.8)
        ax.errorbar(means, y, xerr=halves, fmt="o", ms=4, capsize=3, color="tab:blue")
        ax.set_yticks(range(len(policies)), policies, fontsize=7)
        ax.set_ylim(len(policies) - 0.5, -0.5)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("change (%)", fontsize=7)
        ax.tick_params(axis="x", labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def anytime_figure(times_s: np.ndarray, lines: dict, path: Path, title: str = "") -> None:
    """``quality_ref`` against measurement time (minutes): per policy its mean line and its band.
    ``lines[policy] = (mean, low, high)``, each ``(len(times_s),)`` on the times ``times_s`` (s)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    minutes = np.asarray(times_s) / 60
    for i, (policy, (mean, low, high)) in enumerate(lines.items()):
        colour = f"C{i % 10}"
        ax.fill_between(minutes, low, high, color=colour, alpha=0.2, lw=0)
        ax.plot(minutes, mean, color=colour, lw=1.4, label=policy)
    ax.set_xlabel("measurement time (min)")
    ax.set_ylabel("loop quality_ref")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
