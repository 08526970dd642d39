"""``ctgym dataset build``: fill a measurement data set (``ctgym.dataset``) by playing the env.

The data set is what the environment reads; building one plays the environment, so this lives
above both (the surface layer) and ``ctgym.dataset`` never imports the environment.
"""

from __future__ import annotations

from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from ctgym.config import Config, load_config
from ctgym.dataset import MeasurementStore
from ctgym.errors import ConfigError

__all__ = ["build_dataset", "store_pose_table"]


def build_dataset(
    config: str | Path | Config,
    samples: str,
    out: str | Path,
    *,
    episodes: int = 1,
    seed: int = 0,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fill the store ``out`` for every sample of ``samples`` (a set or one name); resumable.

    Each sample gets ``episodes`` (>= 1) episodes of random valid poses (episode ``e`` seeded
    ``seed + e``, ``seed`` >= 0), its scout scan included; a sample is marked built once they
    all finished. Returns counts: samples built and skipped, entries.

    Raises:
        ConfigError: a bad config, sample set, ``episodes`` or ``seed``, or an ``out`` no data
            set can be written to; all before anything is simulated or written.
    """
    from tqdm import tqdm

    from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
    from ctgym.samples import get_sample, sample_names

    if isinstance(episodes, bool) or not isinstance(episodes, Integral) or episodes < 1:
        raise ConfigError(f"episodes must be an integer >= 1 (random-pose episodes per sample), got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    cfg = load_config(config, overrides)
    names = sample_names(samples)
    env = RoboticCTEnv(config=cfg, sample=names[0], measurement_store=out)  # checks out (ctgym.dataset.check_store)
    store = MeasurementStore(out, cfg)
    if cfg.robot.pose_table:
        store_pose_table(cfg, out)
    built = skipped = 0
    for name in tqdm(names, desc="dataset", unit="sample", disable=not progress):
        key = get_sample(name).key
        if store.is_built(key):
            skipped += 1
            continue
        steps = 0
        for e in range(episodes):
            env.reset(seed=seed + e, options={"sample": name})
            rng = np.random.default_rng(seed + e)
            done = False
            while not done:
                pixels = env.action_masks()[: env.session.dense.npix]  # a pose, never the stop action
                action = int(rng.choice(np.flatnonzero(pixels)))
                _, _, term, trunc, _ = env.step(action)
                steps += 1
                done = term or trunc
        store.mark_built(key, {"sample": name, "episodes": episodes, "steps": steps})
        built += 1
    entries = sum(len(store.for_sample(get_sample(n).key)) for n in names)
    return {"samples": len(names), "built": built, "skipped": skipped, "entries": entries, "folder": str(store.folder)}


def store_pose_table(config: str | Path | Config, out: str | Path | None = None) -> dict[str, Any]:
    """Build (or read and check) the arm's pose table of ``config`` in the data set ``out``, where
    episodes reading it find it (``None``: the cache; ``ctgym.robot.table``).

    Returns the table's ``summary()`` and ``path``, ``file_bytes`` and ``seconds`` (to read or build).

    Raises:
        RobotError: ``out`` holds a table of this config built for another cell.
    """
    from ctgym.robot import RobotCell
    from ctgym.robot.table import table_path

    cfg = load_config(config)
    folder = MeasurementStore(out, cfg).folder if out is not None else None
    cell = RobotCell(cfg, data_folder=folder)
    table = cell.pose_table()
    path = table_path(cell, table.scout_nside, table.loop_nside, folder)
    return {**table.summary(), "path": str(path), "file_bytes": path.stat().st_size, "seconds": cell.table_seconds}
