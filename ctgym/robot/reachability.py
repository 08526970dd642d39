"""Which HEALPix viewing directions the arm can reach: the reachability map, cached on disk.

For every pixel of a HEALPix sphere (RING ordering) the map says whether some roll about the
beam gives a valid acquisition pose (``RobotCell.solve``: sample at the isocentre, collision-free,
no arm part in the beam), and keeps that roll and configuration. Pixels are solved ring by ring
(one ring per task, in parallel over ``os.sched_getaffinity`` cores, each worker with its own
cell); inside a ring each pixel starts from its neighbour's solution, which is nearly exact
after the joint-7 alignment (neighbours on a ring differ by a turn about the holder axis), and
the first pixel of a ring starts cold, so the map does not depend on the number of workers.
Maps are cached as ``.npz`` under ``$CTGYM_CACHE/reachability`` (default
``~/.cache/ctgym``), keyed by the model XML, the solver settings, the fixed IK seeds and Nside.

What limits reachability in the default cell is not the arm's reach but the beam: the fingers
and the hand are rigid with the sample, along the holder axis (the sample's ``-z``), and the
beam pyramid's square cross-section reaches ``sqrt(2)`` times its half-width along the
diagonals. When the beam runs near the sample's ``+z`` (holder toward the source) or ``-z``
(holder toward the detector, where the pyramid is wide), every roll puts the fingers or the hand
in the beam; a longer holder stem lifts the limit. The measured fractions and cones are in
``docs/robot.md``; ``scripts/bench_robot.py --json`` (``reachable_fraction``) measures them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import healpy as hp
import numpy as np

from ctgym.config import Config, config_hash, load_config
from ctgym.errors import RobotError

__all__ = [
    "MAX_NSIDE",
    "ReachabilityMap",
    "cache_root",
    "map_over_cells",
    "reachability_map",
    "save_npz",
    "worker_cell",
    "worker_count",
    "write_reachability",
]

MAX_NSIDE = 256  # 786,432 directions, each an IK solve; the loop sphere's bound too (sphere.loop_nside)
_CACHE_READ_ERRORS = (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, RobotError)


@dataclass(frozen=True, eq=False)
class ReachabilityMap:
    """Reachable directions of one cell on one HEALPix sphere (RING ordering).

    Attributes:
        nside: HEALPix Nside.
        reachable: ``(npix,)`` bool.
        roll_rad: ``(npix,)`` roll of the pose found, rad; NaN where unreachable.
        q: ``(npix, 7)`` joint angles of the pose found, rad; NaN where unreachable.
        key: the cache key (hash of the cell and Nside).
    """

    nside: int
    reachable: np.ndarray
    roll_rad: np.ndarray
    q: np.ndarray
    key: str = ""

    def __post_init__(self):
        npix = hp.nside2npix(self.nside)
        shapes = {"reachable": (npix,), "roll_rad": (npix,), "q": (npix, 7)}
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=bool if name == "reachable" else np.float64)
            if arr.shape != shape:
                raise RobotError(
                    f"ReachabilityMap.{name} must have shape {shape} for nside {self.nside}, got {arr.shape}"
                )
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def npix(self) -> int:
        return int(self.reachable.size)

    @property
    def reachable_fraction(self) -> float:
        return float(self.reachable.mean())

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` atomically (temporary name, then rename)."""
        arrays = {"nside": self.nside, "reachable": self.reachable, "roll_rad": self.roll_rad, "q": self.q}
        return save_npz(path, **arrays, key=self.key)

    @classmethod
    def load(cls, path: str | Path) -> ReachabilityMap:
        """Read a map written by :meth:`save`.

        Raises:
            RobotError: the file is empty, truncated, not an ``.npz`` or lacks an array.
        """
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(int(f["nside"]), f["reachable"], f["roll_rad"], f["q"], str(f["key"]))
        except _CACHE_READ_ERRORS as exc:
            raise RobotError(f"{path}: not a readable reachability map ({type(exc).__name__}: {exc})") from None


def cache_root() -> Path:
    """``$CTGYM_CACHE`` or ``~/.cache/ctgym``."""
    return Path(os.environ.get("CTGYM_CACHE", Path.home() / ".cache" / "ctgym"))


def save_npz(path: str | Path, **arrays) -> Path:
    """Write ``arrays`` to the ``.npz`` ``path`` atomically (temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# -- workers -------------------------------------------------------------------------------
_WORKER_CELL = None


def worker_cell():
    """The :class:`ctgym.robot.RobotCell` a task of :func:`map_over_cells` runs on."""
    assert _WORKER_CELL is not None, "called outside map_over_cells"
    return _WORKER_CELL


def worker_count(n_workers: int | None, n_tasks: int) -> int:
    """Processes for ``n_tasks`` tasks: ``n_workers`` (default: the cores this process may use),
    at most one per task, and 1 inside a daemonic worker (e.g. a vectorised env), which may not
    start processes."""
    if n_workers is None:
        n_workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if mp.current_process().daemon:
        return 1
    return max(1, min(int(n_workers), int(n_tasks)))


def map_over_cells(cell, func, tasks: list, n_workers: int) -> list:
    """``[func(task) for task in tasks]``, each task on a copy of ``cell`` (:func:`worker_cell`):
    here when ``n_workers`` is 1, else in ``n_workers`` processes with a cell each. ``func`` must
    be a module-level function, and a task's result must not depend on the tasks before it."""
    if n_workers <= 1:
        global _WORKER_CELL
        saved, _WORKER_CELL = _WORKER_CELL, cell
        try:
            return [func(t) for t in tasks]
        finally:
            _WORKER_CELL = saved
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with ctx.Pool(
        n_workers,
        initializer=_init_worker,
        initargs=(cell.config.model_dump_json(), cell.scene.params.sample_radius_mm),
    ) as pool:
        return pool.map(func, tasks, chunksize=1)


def _init_worker(config_json: str, sample_radius_mm: float) -> None:
    global _WORKER_CELL
    from ctgym.robot.cell import RobotCell

    _WORKER_CELL = RobotCell(Config.model_validate_json(config_json), sample_radius_mm=sample_radius_mm)


def _solve_ring(args: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Solve every pixel of ring ``ring`` (0-based) of Nside ``nside``."""
    nside, ring = args
    cell = worker_cell()
    start, count = _ring_span(nside, ring)
    pix = np.arange(start, start + count)
    dirs = np.array(hp.pix2vec(nside, pix, nest=False)).T  # (count, 3)
    reachable = np.zeros(count, bool)
    rolls = np.full(count, np.nan)
    qs = np.full((count, 7), np.nan)
    q_prev = None
    for i, d in enumerate(dirs):
        sol = cell.solve(d, q_start=q_prev, max_solutions=1)
        if sol is not None:
            reachable[i], rolls[i], qs[i] = True, sol.roll_rad, sol.q
            q_prev = sol.q
    return pix, reachable, rolls, qs


def _ring_span(nside: int, ring: int) -> tuple[int, int]:
    """First RING pixel and pixel count of ring ``ring`` (0-based, north to south)."""
    n_rings = 4 * nside - 1
    r = ring + 1
    if r < nside:
        return 2 * r * (r - 1), 4 * r
    if r <= 3 * nside:
        return 2 * nside * (nside - 1) + (r - nside) * 4 * nside, 4 * nside
    s = n_rings + 1 - r  # rings counted from the south pole
    return hp.nside2npix(nside) - 2 * s * (s + 1), 4 * s


def _compute(cell, nside: int, n_workers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    npix = hp.nside2npix(nside)
    reachable = np.zeros(npix, bool)
    rolls = np.full(npix, np.nan)
    qs = np.full((npix, 7), np.nan)
    rings = sorted(range(4 * nside - 1), key=lambda r: -_ring_span(nside, r)[1])  # big rings first
    for pix, r, roll, q in map_over_cells(cell, _solve_ring, [(nside, r) for r in rings], n_workers):
        reachable[pix], rolls[pix], qs[pix] = r, roll, q
    return reachable, rolls, qs


def reachability_map(
    cell, nside: int, cache_dir: str | Path | None = None, n_workers: int | None = None
) -> ReachabilityMap:
    """The reachability map of ``cell`` on a HEALPix sphere of ``nside`` (RING), cached on disk.

    Args:
        cell: a :class:`ctgym.robot.RobotCell`.
        nside: HEALPix Nside (any positive integer; RING ordering needs no power of two).
        cache_dir: folder of the cache (default ``cache_root() / "reachability"``).
        n_workers: processes (default: the cores this process may use).
    """
    nside = _check_nside(nside)
    folder = Path(cache_dir) if cache_dir is not None else cache_root() / "reachability"
    key = config_hash(cell.cache_key(), {"nside": nside})
    path = folder / f"reachability_nside{nside}_{key}.npz"
    if path.is_file():
        try:
            cached = ReachabilityMap.load(path)
            if cached.key == key and cached.nside == nside:
                return cached
        except RobotError:
            pass  # empty, corrupt or stale: recompute and overwrite
    reachable, rolls, qs = _compute(cell, nside, worker_count(n_workers, 4 * nside - 1))
    result = ReachabilityMap(nside, reachable, rolls, qs, key)
    result.save(path)
    return result


def _check_nside(nside) -> int:
    try:
        ok = int(nside) == nside and 1 <= nside <= MAX_NSIDE
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise RobotError(f"nside must be an integer from 1 to {MAX_NSIDE}, got {nside!r}")
    return int(nside)


def write_reachability(config: Config | str | None, nside: int, out_dir: str | Path) -> dict:
    """Compute (or load) the map for ``config`` and write ``reachability_nside{N}.fits`` and ``.png``.

    The FITS holds two HEALPix fields (RING): ``REACHABLE`` (1 or 0) and ``ROLL_RAD`` (the roll
    found, ``healpy.UNSEEN`` where unreachable). The PNG is a Mollweide view of ``REACHABLE``.

    Returns:
        ``{"nside", "npix", "n_reachable", "reachable_fraction", "fits", "png", "cache_key",
        "seconds"}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ctgym.robot.cell import RobotCell

    nside = _check_nside(nside)
    cfg = config if isinstance(config, Config) else load_config(config)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RobotError(f"output folder {str(out)!r} exists and is not a folder")
    t0 = time.perf_counter()
    cell = RobotCell(cfg)
    rmap = reachability_map(cell, nside)
    seconds = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)  # only once there is something to write
    fits = out / f"reachability_nside{rmap.nside}.fits"
    png = out / f"reachability_nside{rmap.nside}.png"
    roll = np.where(rmap.reachable, rmap.roll_rad, hp.UNSEEN)
    tmp_fits = fits.with_name(fits.name + ".tmp.fits")
    hp.write_map(
        str(tmp_fits),
        [rmap.reachable.astype(np.float32), roll.astype(np.float32)],
        nest=False,
        column_names=["REACHABLE", "ROLL_RAD"],
        overwrite=True,
        dtype=np.float32,
    )
    os.replace(tmp_fits, fits)
    hp.mollview(
        rmap.reachable.astype(float),
        nest=False,
        min=0,
        max=1,
        cmap="viridis",
        title=f"Reachable viewing directions, Nside {rmap.nside}: {100 * rmap.reachable_fraction:.1f} %",
        unit="reachable",
        cbar=True,
    )
    hp.graticule(dpar=30, dmer=45, alpha=0.4)
    fig = plt.gcf()
    tmp_png = png.with_name(png.name + ".tmp.png")
    fig.savefig(tmp_png, dpi=100)
    plt.close(fig)
    os.replace(tmp_png, png)
    return {
        "nside": rmap.nside,
        "npix": rmap.npix,
        "n_reachable": int(rmap.reachable.sum()),
        "reachable_fraction": rmap.reachable_fraction,
        "fits": str(fits),
        "png": str(png),
        "cache_key": rmap.key,
        "seconds": seconds,
    }
