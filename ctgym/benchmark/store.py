"""The benchmark's folder on disk: its arguments, one JSON (and reconstruction) per episode,
the CSV assembled from them. Every file is written to a temporary name and renamed, so an
interrupted benchmark leaves finished episodes whole and nothing half-written.

| path | content |
| --- | --- |
| ``benchmark.json`` | the arguments of the first run (an agent file's hash and steps too); a rerun must give the same |
| ``episodes/<key>.json`` | one finished episode's record (written last) |
| ``episodes/<key>.npy`` | its final reconstruction, float32 ``(nz, ny, nx)``, 1/mm (written first) |
| ``results.csv`` | one row per episode (see ``CSV_COLUMNS``) |
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import re
from pathlib import Path

import numpy as np

from ctgym.benchmark.episode import EpisodeTask
from ctgym.errors import ConfigError
from ctgym.outdir import write_atomic

__all__ = [
    "CSV_COLUMNS",
    "MANIFEST",
    "TIMING_COLUMNS",
    "DamagedEpisode",
    "check_manifest",
    "csv_columns",
    "episode_key",
    "episode_paths",
    "finished_episodes",
    "read_episode",
    "write_atomic",
    "write_csv",
    "write_episode",
]

CSV_COLUMNS = (
    "policy",
    "sample",
    "seed",
    "budget",
    "n_acquired",
    "stopped",
    "n_attempted",
    "n_scout",
    "failures_unreachable",
    "failures_hardware",
    "failures_calibration",
    "measurement_time_s",
    "move_time_s",
    "episode_return",
    "compute_time_s",
)
"""The columns before the metrics; ``policy_class``, ``policy_params`` and ``config`` follow them."""

TIMING_COLUMNS = ("compute_time_s",)
"""Columns that vary from run to run of the same episode (wall-clock time)."""


def dumps(obj) -> str:
    """Strict JSON (no NaN or Infinity)."""
    return json.dumps(obj, indent=2, allow_nan=False)


def episode_key(task: EpisodeTask) -> str:
    """A file name for a task: readable parts and a hash of the whole task."""
    digest = hashlib.sha256(json.dumps(task.as_dict(), sort_keys=True).encode()).hexdigest()[:10]
    slug = re.sub(r"[^A-Za-z0-9=.-]+", "_", f"{task.policy}--{task.sample}--seed{task.seed}")[-80:]
    return f"{slug}--{digest}"


def episode_paths(out_dir: Path, task: EpisodeTask) -> tuple[Path, Path]:
    """``(record, reconstruction)`` paths of a task's episode."""
    # appended, not with_suffix: a key holds dots (ppo:PATH.zip, r=7.5), and with_suffix would
    # cut the key at its last dot, so tasks that differ after it would share one file
    base = str(Path(out_dir) / "episodes" / episode_key(task))
    return Path(base + ".json"), Path(base + ".npy")


def write_episode(out_dir: Path, task: EpisodeTask, record: dict, volume: np.ndarray) -> None:
    """Write an episode's reconstruction, then its record (the record marks it finished)."""
    json_path, npy_path = episode_paths(out_dir, task)
    buf = io.BytesIO()
    np.save(buf, np.asarray(volume, dtype=np.float32))
    write_atomic(npy_path, buf.getvalue())
    write_atomic(json_path, dumps(record))


class DamagedEpisode(Exception):
    """An episode's files are on disk but cannot be read back (``path``: the damaged file)."""

    def __init__(self, path: Path, why: str):
        super().__init__(f"{path}: {why}")
        self.path, self.why = Path(path), why


def read_episode(out_dir: Path, task: EpisodeTask) -> dict | None:
    """The record of a finished episode, or ``None`` if it has not finished: an episode is
    finished when both its record and its reconstruction are on disk.

    Raises:
        DamagedEpisode: the record is not a JSON record of ``task``, or the reconstruction is not
            a whole ``.npy`` file; the record is removed, so the episode reads as unfinished.
    """
    json_path, npy_path = episode_paths(out_dir, task)
    if not (json_path.is_file() and npy_path.is_file()):
        return None
    try:
        record = json.loads(json_path.read_text())
        if not isinstance(record, dict) or record.get("task") != json.loads(json.dumps(task.as_dict())):
            raise DamagedEpisode(json_path, "not the record of this episode")
        _check_npy(npy_path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        json_path.unlink(missing_ok=True)
        raise DamagedEpisode(json_path, str(exc)) from None
    except DamagedEpisode:
        json_path.unlink(missing_ok=True)
        raise
    return record


def _check_npy(path: Path) -> None:
    """Raise ``DamagedEpisode`` unless ``path`` holds a whole float32 ``.npy`` array (header and size)."""
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            if version not in readers:
                raise ValueError(f".npy version {version}")
            shape, _, dtype = readers[version](fh)
            offset = fh.tell()
    except (OSError, ValueError) as exc:
        raise DamagedEpisode(path, f"not a .npy file ({exc})") from None
    expected = offset + int(np.prod(shape)) * dtype.itemsize
    size = path.stat().st_size
    if dtype != np.float32 or size != expected:
        raise DamagedEpisode(path, f"{size} bytes, a whole {dtype} array of shape {shape} takes {expected}")


def read_volume(out_dir: Path, task: EpisodeTask) -> np.ndarray | None:
    _, npy_path = episode_paths(out_dir, task)
    return np.load(npy_path) if npy_path.is_file() else None


MANIFEST = "benchmark.json"
"""The file in a benchmark folder that records its arguments."""


def finished_episodes(out_dir: Path) -> int:
    """How many episode records a benchmark folder holds (finished episodes, damaged ones included)."""
    folder = Path(out_dir) / "episodes"
    return sum(1 for _ in folder.glob("*.json")) if folder.is_dir() else 0


def check_manifest(out_dir: Path, manifest: dict) -> None:
    """Record the arguments of a new benchmark folder, or check a rerun's against them.

    A folder with no finished episode holds nothing to protect: its manifest (from a run that
    failed or was stopped before its first episode finished) is replaced.

    Raises:
        ConfigError: the folder holds another benchmark (the differing arguments named), an
            agent file changed since the first run (named), a damaged manifest, or files that
            are not a benchmark's.
    """
    out_dir = Path(out_dir)
    path = out_dir / MANIFEST
    n = finished_episodes(out_dir)
    if path.is_file() and n:
        try:
            old = json.loads(path.read_text())
            if not isinstance(old, dict):
                raise ValueError(f"a JSON {type(old).__name__}, not an object")
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ConfigError(
                f"{str(path)!r} is damaged ({exc}); it records the arguments of the benchmark whose {n} finished "
                f"episode(s) are in {str(out_dir)!r}: restore it, or delete {str(out_dir)!r} to start again, or "
                "choose another --out"
            ) from None
        _check_agents(out_dir, old.get("agents") or {}, manifest.get("agents") or {})
        diff = [k for k in sorted(set(old) | set(manifest)) if old.get(k) != manifest.get(k)]
        if diff:
            detail = "; ".join(f"{k}: first run {old.get(k)!r}, now {manifest.get(k)!r}" for k in diff)
            raise ConfigError(
                f"{str(out_dir)!r} holds a benchmark run with other arguments ({detail}); "
                "rerun with the same arguments to resume it, or choose another --out"
            )
        return
    if out_dir.exists() and any(not _ours(p, path.is_file()) for p in out_dir.iterdir()):
        raise ConfigError(f"{str(out_dir)!r} exists and is not a benchmark folder; choose another --out")
    write_atomic(path, dumps(manifest))


def _ours(p: Path, has_manifest: bool) -> bool:
    """Whether a benchmark could have left ``p`` in its folder (with its manifest: its outputs,
    a temporary file; without: nothing)."""
    outputs = {MANIFEST, "episodes", "figures", "results.csv", "report.md"}
    return has_manifest and (p.name in outputs or p.name.startswith("."))


def _check_agents(out_dir: Path, old: dict, new: dict) -> None:
    """Refuse a resume whose agent files are not the ones the first run played."""
    for spec, first in old.items():
        now = new.get(spec)
        if now is not None and now != first:
            raise ConfigError(
                f"agent file {spec.partition(':')[2]!r} has changed since the benchmark in {str(out_dir)!r} started "
                f"(sha256 {first.get('sha256', '?')[:12]}, {first.get('num_timesteps')} steps then; "
                f"{now.get('sha256', '?')[:12]}, {now.get('num_timesteps')} steps now): put the first file back to "
                "resume, or choose another --out"
            )


def csv_columns(metric_names) -> list[str]:
    return [*CSV_COLUMNS, *metric_names, "policy_class", "policy_params", "config"]


def csv_row(record: dict, metric_names) -> dict:
    # a record written before the stop action existed has no "stopped": its policy could not stop
    row = {k: record.get(k, False) if k == "stopped" else record[k] for k in CSV_COLUMNS}
    row.update({m: record["metrics"].get(m) for m in metric_names})
    row["policy_class"] = record["played"]["class"]
    row["policy_params"] = json.dumps(record["played"]["params"], sort_keys=True, allow_nan=False)
    row["config"] = record["config"]
    return {k: "" if v is None else (repr(v) if isinstance(v, float) else v) for k, v in row.items()}


def write_csv(path: Path, records: list[dict], metric_names) -> None:
    """``results.csv``: one row per record; a missing figure is an empty cell."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=csv_columns(metric_names), lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow(csv_row(record, metric_names))
    write_atomic(path, buf.getvalue())
