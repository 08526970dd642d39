"""A measurement data set on disk: images simulated once, served to every episode and worker.

An image is a fixed function of the sample and the pose: its noise and pose error are seeded by
``(sample key, direction, roll)``, the key ``AcquisitionSession`` caches measurements under. A
``MeasurementStore`` keeps those entries (the simulated, calibrated ``Acquired`` and its
reprojection error), each sample's scout scan (``ScoutState``, where it can be replayed) and its
ground truth and quality masks (``SampleReference``), as files, one per key, under a folder per
config (the hash of the sections an image depends on) and sample::

    DIR/ctgym-dataset.json                        the format version, written when DIR is first opened
    DIR/<config hash>/<sample key>/<key hash>.pt
    DIR/<config hash>/<sample key>/built.json     the sample's build finished
    DIR/<config hash>/robot/                      the arm's pose table and its moves' plans (ctgym.robot.table)

A folder whose entries were written by another format version (or by ctgym before versions,
without ``ctgym-dataset.json``) is refused: its images or references are not the ones this
code would simulate, so serving them would silently change episodes.

The env reads it with ``measurement_store=DIR``: a stored pose is served, any other is simulated
and written through, so episodes are the same with or without the store. Files are written to a
temporary name and renamed, so workers can share one store and an interrupted build leaves no
half-written entry. ``ctgym.dataset_build.build_dataset`` plays episodes on each sample of a set
(the scout scan always, then random valid poses) and is resumable: a sample with ``built.json``
is skipped. This module never imports the environment: the environment reads the data set.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path
from typing import Any

import torch

from ctgym.acquisition import SampleReference, ScoutState
from ctgym.config import Config, config_hash
from ctgym.errors import ConfigError, CtGymError
from ctgym.outdir import check_out_dir

__all__ = ["FORMAT_FILE", "FORMAT_VERSION", "MeasurementStore", "SampleMeasurements", "check_format", "check_store"]

FORMAT_VERSION = 2
"""The data-set format: bumped whenever stored images or references change (2: scatter, metals
and a reference reconstruction; 1: unversioned folders written before)."""

FORMAT_FILE = "ctgym-dataset.json"


def _image_hash(cfg: Config) -> str:
    """The config sections an image depends on (not ``robot.pose_table``: an image is a function of the pose)."""
    robot = cfg.robot.model_dump(mode="json", exclude={"pose_table"})
    return config_hash(cfg.scanner, cfg.physics, robot, cfg.calibration, cfg.recon.loop_binning, cfg.device)


class SampleMeasurements:
    """The store's entries of one sample, with the mapping methods ``AcquisitionSession`` uses."""

    def __init__(self, folder: Path, device: str):
        self.folder = folder
        self.device = device
        self.hits = 0
        self.misses = 0

    def _path(self, key) -> Path:
        return self.folder / (hashlib.sha256(repr(key).encode()).hexdigest()[:32] + ".pt")

    def get(self, key, default=None):
        path = self._path(key)
        if not path.is_file():
            self.misses += 1
            return default
        try:
            entry = torch.load(path, map_location=self.device, weights_only=False)
            found = entry["key"] == repr(key)  # False on a hash collision: not this pose
            if "scout" in entry:
                value = entry["scout"]
            elif "reference" in entry:
                value = SampleReference(*entry["reference"])
                for masks in (value.masks_loop, value.masks_final):
                    for m in masks:
                        m.setflags(write=False)  # as ctgym.metrics keeps them: shared, never written
            else:
                value = (entry["acquired"], entry["reprojection_px"], entry["failure"])
        except (OSError, EOFError, RuntimeError, pickle.UnpicklingError, KeyError, TypeError):
            found = False  # an unreadable entry (a torn or foreign file) is simulated again
        if not found:
            self.misses += 1
            return default
        self.hits += 1
        return value

    def __contains__(self, key) -> bool:
        return self._path(key).is_file()

    def __setitem__(self, key, value) -> None:
        if isinstance(value, ScoutState):  # a scout scan's result, the pool's tensors on the CPU
            entry = {"key": repr(key), "scout": value._replace(items=[a.to("cpu") for a in value.items])}
        elif isinstance(value, SampleReference):  # the sample's volumes (on the CPU) and masks, plain tuples on disk
            entry = {"key": repr(key), "reference": tuple(value.to("cpu"))}
        else:
            acquired, reprojection_px, failure = value
            acquired = acquired.to("cpu") if acquired is not None else None
            entry = {"key": repr(key), "acquired": acquired, "reprojection_px": reprojection_px, "failure": failure}
        path = self._path(key)
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        torch.save(entry, tmp)
        os.replace(tmp, path)

    def __len__(self) -> int:
        return sum(1 for _ in self.folder.glob("*.pt")) if self.folder.is_dir() else 0


class MeasurementStore:
    """A measurement data set under ``root`` for one config (see the module docstring)."""

    def __init__(self, root: str | Path, config: Config):
        self.root = check_format(root)
        self.config = config
        self.folder = self.root / _image_hash(config)

    def for_sample(self, sample_key: str) -> SampleMeasurements:
        return SampleMeasurements(self.folder / sample_key, self.config.device)

    def is_built(self, sample_key: str) -> bool:
        return (self.folder / sample_key / "built.json").is_file()

    def mark_built(self, sample_key: str, info: dict[str, Any]) -> None:
        """Record that the sample's build finished (a later build skips it).

        Raises:
            CtGymError: the sample has no measurement stored: an empty sample is never marked built.
        """
        folder = self.folder / sample_key
        if len(self.for_sample(sample_key)) == 0:
            raise CtGymError(f"sample {sample_key!r} has no measurement in {str(folder)!r}; not marking it built")
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / "built.json.tmp"
        tmp.write_text(json.dumps(info, indent=2, allow_nan=False))
        os.replace(tmp, folder / "built.json")


def _holds_entries(root: Path) -> bool:
    return any(next(root.glob(pattern), None) is not None for pattern in ("*/*/*.pt", "*/*/built.json"))


def _foreign_format(root: Path) -> str | None:
    """The format version ``root``'s entries were written by, where it is not this one; None for a
    data set of this format or a new or empty folder."""
    path = root / FORMAT_FILE
    if path.is_file():
        try:
            info = json.loads(path.read_text())
            found = f"{info['format_version']!r} (written by ctgym {info.get('ctgym_version', '?')})"
        except (OSError, ValueError, TypeError, KeyError):
            info, found = {}, f"unknown (unreadable {FORMAT_FILE})"
        return None if info.get("format_version") == FORMAT_VERSION else found
    if root.is_dir() and _holds_entries(root):
        return f"1 (no {FORMAT_FILE}: written by ctgym before data-set versions)"
    return None


def check_store(root: str | Path) -> Path:
    """``root`` as a ``Path`` once it is known to be usable as a data set of this format; writes nothing.

    Raises:
        ConfigError: ``root`` is empty, a file or under one, in a folder nothing can be created in
            (``ctgym.outdir.check_out_dir``), or holds entries of another format version, or of none.
    """
    from ctgym import __version__

    root = check_out_dir(root, what="measurement data set")
    found = _foreign_format(root)
    if found is None:
        return root
    raise ConfigError(
        f"measurement data set {str(root)!r} has format version {found}, this ctgym ({__version__}) reads "
        f"version {FORMAT_VERSION}: its images and references are no longer the ones simulated now. "
        f"Delete the folder and rebuild it with `ctgym dataset build --out {root}` (or build into another folder)"
    )


def check_format(root: str | Path) -> Path:
    """Make ``root`` a data set of this format: refuse one of another (``check_store``), mark a new
    or empty one; returns it as a ``Path``."""
    from ctgym import __version__

    root = check_store(root)
    path = root / FORMAT_FILE
    if path.is_file():
        return root
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f"{FORMAT_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"format_version": FORMAT_VERSION, "ctgym_version": __version__}, indent=2))
    os.replace(tmp, path)
    return root
