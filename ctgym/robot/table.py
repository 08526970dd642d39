"""The pose table: the arm's work as a lookup where it repeats.

An episode asks the arm for the directions of two HEALPix spheres only, the scout sphere's and
the loop sphere's pixels (``sphere.scout_nside``, ``sphere.loop_nside``), so the poses it can
reach are a fixed function of the cell. :class:`PoseTable` holds one IK solution for every such
direction at each of the ``robot.n_rolls`` rolls (``q`` NaN where the roll has none), solved
once per cell: ring by ring (as the reachability map), each roll warm-started from the same
roll's solution at the ring's previous pixel, the first pixel of a ring from the fixed seeds, so
the table does not depend on the number of workers. With ``robot.pose_table`` (the default)
:meth:`ctgym.robot.RobotCell.pose` picks, among a table direction's valid rolls, the one the
arm reaches quickest from where it stands: the shortest straight move in time (ruckig with the
motion model's limits, which is what almost every move is; the slowest-joint travel time at the
velocity limits, what ``RobotCell.solve`` ranks by, ignores the accelerations that set the time
of these short moves, and measured longer episodes, ``docs/robot.md``). The arm always stops at
a table configuration unless a hardware failure stops it mid-path.

A move between two table configurations (the home configuration counts as one) is then a
fixed function of the pair: its planner seed is :func:`pair_seed` of the two configurations,
not a draw of the episode, so its plan (path, planner, duration, the roll reached) is computed
on first use by the live planner and kept: in memory (:class:`PlanCache`, an LRU per cell) and,
where the cell has a data folder (a measurement data set's config folder), on disk, so that a
training run pays each pair once. A move from anywhere else (where a hardware failure left the
arm) is planned live, with the same seed rule, and not kept.

Where a table is kept: in a measurement data set, ``<data set>/<config hash>/robot/`` holds
``table_scout{S}_loop{L}.npz`` and ``plans/<xx>/<hash>.json``; a table there built for another
cell (another ``RobotCell.cache_key()``: model, solver, seeds, library or code versions) is
refused with a message naming both keys, not rebuilt behind the data set's back. Without a data
set the table is cached under ``$CTGYM_CACHE/robot-table`` with its key in the file name (a
stale one is simply not found; a new data set copies the cache's table where it has one) and
plans live in memory only.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import healpy as hp
import numpy as np

from ctgym.cache import LRUCache
from ctgym.config import config_hash
from ctgym.errors import RobotError
from ctgym.geometry import rotation_from_direction
from ctgym.robot.ik import PoseSolution
from ctgym.robot.reachability import (
    _check_nside,
    _ring_span,
    cache_root,
    map_over_cells,
    save_npz,
    worker_cell,
    worker_count,
)

__all__ = [
    "PLAN_CACHE",
    "ROBOT_FOLDER",
    "PlanCache",
    "PlannedMove",
    "PoseTable",
    "load_pose_table",
    "pair_seed",
    "table_key",
]

_TABLE_VERSION = 1  # bump when the table's construction changes what it holds
_PLAN_VERSION = 2  # bump when a pair's plan changes (2: a blocked roll's alternatives quickest first)
ROBOT_FOLDER = "robot"
"""The folder of a data set's config folder that holds its pose table and plans."""
PLAN_CACHE = 20_000
"""Plans a cell keeps in memory (each a few waypoints of 7 floats, under 1 kB)."""
_READ_ERRORS = (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile)


def table_key(cell, scout_nside: int, loop_nside: int) -> str:
    """The key of ``cell``'s table for two spheres: its ``cache_key()``, the two Nsides, the table's version."""
    return config_hash(cell.cache_key(), {"scout_nside": scout_nside, "loop_nside": loop_nside}, _TABLE_VERSION)


def pair_seed(q_from, q_to) -> int:
    """The planner seed of a table move: a fixed function of its two configurations, in ``[0, 2^31 - 1)``."""
    blob = np.asarray(q_from, dtype=np.float64).tobytes() + np.asarray(q_to, dtype=np.float64).tobytes()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little") % (2**31 - 1)


def _direction_key(direction) -> tuple:
    """A direction as the measurement cache keys it (9 decimals)."""
    return tuple(np.round(np.asarray(direction, dtype=np.float64).reshape(3), 9))


@dataclass(frozen=True, eq=False)
class PoseTable:
    """One IK solution per (direction, roll) of the scout and loop spheres of one cell.

    Attributes:
        scout_nside, loop_nside: the spheres covered.
        directions: ``(D, 3)`` unit beam directions (sample frame): the loop sphere's pixels
            (RING order), then the scout sphere's.
        rolls: ``(R,)`` rolls about the beam, rad (``PoseSolver.rolls()``).
        q: ``(D, R, 7)`` joint angles, rad; NaN where the roll has no valid pose.
        errors: ``(D, R, 2)`` position (mm) and orientation (deg) error of ``q``'s forward
            kinematics; NaN where invalid.
        key: :func:`table_key` of the cell and the spheres.
    """

    scout_nside: int
    loop_nside: int
    directions: np.ndarray
    rolls: np.ndarray
    q: np.ndarray
    errors: np.ndarray
    key: str
    _index: dict = field(init=False, repr=False)
    _entries: dict = field(init=False, repr=False)

    def __post_init__(self):
        n_dir = hp.nside2npix(self.loop_nside) + hp.nside2npix(self.scout_nside)
        n_roll = np.asarray(self.rolls).size
        shapes = {"directions": (n_dir, 3), "rolls": (n_roll,), "q": (n_dir, n_roll, 7), "errors": (n_dir, n_roll, 2)}
        for name, shape in shapes.items():
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.shape != shape:
                raise RobotError(f"PoseTable.{name} must have shape {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        index: dict = {}
        for d, direction in enumerate(self.directions):
            index.setdefault(_direction_key(direction), d)  # a direction on both spheres: its loop entry
        object.__setattr__(self, "_index", index)
        valid = self.valid
        entries = {self.q[d, r].tobytes(): (int(d), int(r)) for d, r in zip(*np.nonzero(valid), strict=True)}
        object.__setattr__(self, "_entries", entries)

    @property
    def valid(self) -> np.ndarray:
        """``(D, R)`` bool: the roll has a valid pose."""
        return ~np.isnan(self.q[..., 0])

    @property
    def nbytes(self) -> int:
        return int(self.directions.nbytes + self.rolls.nbytes + self.q.nbytes + self.errors.nbytes)

    def summary(self) -> dict:
        """What the table holds: its key, spheres, entries valid and directions reachable (JSON-able)."""
        valid = self.valid
        n_loop = hp.nside2npix(self.loop_nside)
        return {
            "key": self.key,
            "scout_nside": self.scout_nside,
            "loop_nside": self.loop_nside,
            "directions": int(valid.shape[0]),
            "rolls": int(valid.shape[1]),
            "valid_entries": int(valid.sum()),
            "valid_fraction": float(valid.mean()),
            "loop_reachable_fraction": float(valid[:n_loop].any(axis=1).mean()),
            "scout_reachable_fraction": float(valid[n_loop:].any(axis=1).mean()),
            "nbytes": self.nbytes,
        }

    def direction_index(self, direction) -> int | None:
        """The table row of a viewing direction, or ``None`` if the table does not hold it."""
        return self._index.get(_direction_key(direction))

    def entry_of(self, q) -> tuple[int, int] | None:
        """``(direction row, roll index)`` of a table configuration (exactly equal), else ``None``."""
        return self._entries.get(np.asarray(q, dtype=np.float64).tobytes())

    def rolls_by_time(self, d: int, q_from, planner) -> list[int]:
        """The valid rolls of row ``d``, quickest first: by the duration of the straight move from
        ``q_from`` (``planner.segment_duration``, s; ties to the lower roll index)."""
        rolls = np.flatnonzero(self.valid[d])
        cost = [planner.segment_duration(q_from, self.q[d, r]) for r in rolls]
        return [int(r) for r in rolls[np.argsort(cost, kind="stable")]]

    def solution(self, d: int, r: int) -> PoseSolution:
        """The :class:`PoseSolution` of entry ``(d, r)`` (which must be valid)."""
        direction, roll = self.directions[d], float(self.rolls[r])
        return PoseSolution(
            direction=direction,
            roll_rad=roll,
            q=self.q[d, r],
            rotation=rotation_from_direction(direction, roll),
            translation_mm=np.zeros(3),
            position_error_mm=float(self.errors[d, r, 0]),
            orientation_error_deg=float(self.errors[d, r, 1]),
        )

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` atomically."""
        return save_npz(
            path,
            scout_nside=self.scout_nside,
            loop_nside=self.loop_nside,
            directions=self.directions,
            rolls=self.rolls,
            q=self.q,
            errors=self.errors,
            key=self.key,
        )

    @classmethod
    def load(cls, path: str | Path) -> PoseTable:
        """Read a table written by :meth:`save`; ``RobotError`` if it is not one."""
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(
                    int(f["scout_nside"]),
                    int(f["loop_nside"]),
                    f["directions"],
                    f["rolls"],
                    f["q"],
                    f["errors"],
                    str(f["key"]),
                )
        except _READ_ERRORS as exc:
            raise RobotError(f"{path}: not a readable pose table ({type(exc).__name__}: {exc})") from None


# -- building ------------------------------------------------------------------------------
def _solve_table_ring(args: tuple[int, int, int]) -> tuple[int, np.ndarray, np.ndarray]:
    """Solve every roll of every pixel of ring ``ring`` of Nside ``nside``; rows from ``offset``."""
    nside, ring, offset = args
    cell = worker_cell()
    start, count = _ring_span(nside, ring)
    dirs = np.array(hp.pix2vec(nside, np.arange(start, start + count), nest=False)).T  # (count, 3)
    rolls = cell.solver.rolls()
    qs = np.full((count, rolls.size, 7), np.nan)
    errors = np.full((count, rolls.size, 2), np.nan)
    q_prev: list[np.ndarray | None] = [None] * rolls.size
    for i, d in enumerate(dirs):
        for k, roll in enumerate(rolls):
            sol = cell.solve(d, q_start=q_prev[k], max_solutions=1, rolls=[roll])
            if sol is not None:
                qs[i, k], errors[i, k] = sol.q, (sol.position_error_mm, sol.orientation_error_deg)
                q_prev[k] = sol.q
    return offset + start, qs, errors


def build_pose_table(cell, scout_nside: int, loop_nside: int, n_workers: int | None = None) -> PoseTable:
    """Solve ``cell``'s table for the two spheres (every ring a task, in parallel; see the module docstring)."""
    scout_nside, loop_nside = _check_nside(scout_nside), _check_nside(loop_nside)
    n_loop = hp.nside2npix(loop_nside)
    tasks = [(loop_nside, r, 0) for r in range(4 * loop_nside - 1)]
    tasks += [(scout_nside, r, n_loop) for r in range(4 * scout_nside - 1)]
    tasks.sort(key=lambda t: -_ring_span(t[0], t[1])[1])  # big rings first
    rolls = cell.solver.rolls()
    n_dir = n_loop + hp.nside2npix(scout_nside)
    qs = np.full((n_dir, rolls.size, 7), np.nan)
    errors = np.full((n_dir, rolls.size, 2), np.nan)
    for first, q, err in map_over_cells(cell, _solve_table_ring, tasks, worker_count(n_workers, len(tasks))):
        qs[first : first + len(q)], errors[first : first + len(q)] = q, err
    directions = np.concatenate(
        [np.array(hp.pix2vec(n, np.arange(hp.nside2npix(n)), nest=False)).T for n in (loop_nside, scout_nside)]
    )
    return PoseTable(scout_nside, loop_nside, directions, rolls, qs, errors, table_key(cell, scout_nside, loop_nside))


def table_path(cell, scout_nside: int, loop_nside: int, data_folder: str | Path | None) -> Path:
    """Where ``cell``'s table lives: in the data folder (fixed name) or the cache (key in the name)."""
    if data_folder is not None:
        return Path(data_folder) / ROBOT_FOLDER / f"table_scout{scout_nside}_loop{loop_nside}.npz"
    key = table_key(cell, scout_nside, loop_nside)
    return cache_root() / "robot-table" / f"robot-table_scout{scout_nside}_loop{loop_nside}_{key}.npz"


def load_pose_table(
    cell, scout_nside: int, loop_nside: int, data_folder: str | Path | None = None, n_workers: int | None = None
) -> tuple[PoseTable, float]:
    """``cell``'s table for the two spheres, read or built (and stored), and the seconds it took.

    Raises:
        RobotError: the data folder holds a table of another key (built for another cell).
    """
    scout_nside, loop_nside = _check_nside(scout_nside), _check_nside(loop_nside)
    t0 = time.perf_counter()
    path = table_path(cell, scout_nside, loop_nside, data_folder)
    key = table_key(cell, scout_nside, loop_nside)
    if path.is_file():
        try:
            table = PoseTable.load(path)
        except RobotError:
            table = None  # empty or torn: rebuilt and overwritten
        if table is not None and table.key == key:
            return table, time.perf_counter() - t0
        if table is not None and data_folder is not None:
            raise RobotError(
                f"the pose table {str(path)!r} was built for the cell key {table.key!r}, but this config's cell "
                f"(scout Nside {scout_nside}, loop Nside {loop_nside}) has key {key!r}: another model, solver, "
                "seed table or MuJoCo/mink version made it. Delete the file (the next episode rebuilds it) or "
                "rebuild it with `ctgym robot-table --config CONFIG --out DATASET`"
            )
    table = _cached(cell, scout_nside, loop_nside, key) if data_folder is not None else None
    if table is None:
        table = build_pose_table(cell, scout_nside, loop_nside, n_workers)
    table.save(path)
    return table, time.perf_counter() - t0


def _cached(cell, scout_nside: int, loop_nside: int, key: str) -> PoseTable | None:
    """The cache's table of this key, if it has one (a new data set takes it rather than solving again)."""
    path = table_path(cell, scout_nside, loop_nside, None)
    try:
        table = PoseTable.load(path) if path.is_file() else None
    except RobotError:
        return None
    return table if table is not None and table.key == key else None


# -- plans ---------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlannedMove:
    """A move's plan between two table configurations: where it went and what it takes.

    Attributes:
        roll: roll index reached (another than asked when the asked one was blocked).
        path: ``(K, 7)`` joint waypoints, rad.
        planner: ``"direct"`` or ``"rrtconnect"``.
        motion_s: the motion's duration, s.
    """

    roll: int
    path: np.ndarray
    planner: str
    motion_s: float

    def __post_init__(self):
        path = np.array(self.path, dtype=np.float64)
        path.setflags(write=False)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "roll", int(self.roll))
        object.__setattr__(self, "motion_s", float(self.motion_s))


BLOCKED = "blocked"
"""What :meth:`PlanCache.get` returns for a pair with no collision-free path to any roll."""


class PlanCache:
    """The plans of one table's moves: an LRU in memory, backed by a folder where there is one.

    Args:
        key: the table's key (a plan belongs to one table and one version of the planning rule).
        folder: where plans are written and read (``<data folder>/robot/plans``), or ``None``.
        maxsize: plans kept in memory.
    """

    def __init__(self, key: str, folder: str | Path | None = None, maxsize: int = PLAN_CACHE):
        self.key = f"{key}/plans-v{_PLAN_VERSION}"
        self.folder = Path(folder) if folder is not None else None
        self._memory = LRUCache(maxsize=maxsize)
        self.stats = {"memory": 0, "disk": 0, "planned": 0}

    def _name(self, q_from, q_to) -> str:
        blob = self.key.encode() + np.asarray(q_from).tobytes() + np.asarray(q_to).tobytes()
        return hashlib.sha256(blob).hexdigest()[:32]

    def get(self, q_from, q_to) -> PlannedMove | str | None:
        """The kept plan from ``q_from`` to ``q_to``, :data:`BLOCKED`, or ``None`` if not kept."""
        name = self._name(q_from, q_to)
        hit = self._memory.get(name)
        if hit is not None:
            self.stats["memory"] += 1
            return hit
        hit = self._read(name, q_from, q_to)
        if hit is not None:
            self.stats["disk"] += 1
            self._memory.put(name, hit)
        return hit

    def put(self, q_from, q_to, plan: PlannedMove | str) -> None:
        """Keep ``plan`` (or :data:`BLOCKED`) for the pair, on disk too where there is a folder."""
        self.stats["planned"] += 1
        name = self._name(q_from, q_to)
        self._memory.put(name, plan)
        if self.folder is None:
            return
        entry = {"plan_key": self.key, "q_from": list(map(float, q_from)), "q_to": list(map(float, q_to))}
        if plan == BLOCKED:
            entry["blocked"] = True
        else:
            entry.update(roll=plan.roll, planner=plan.planner, motion_s=plan.motion_s, path=plan.path.tolist())
        path = self.folder / name[:2] / f"{name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(entry, allow_nan=False))
        os.replace(tmp, path)

    def _read(self, name: str, q_from, q_to) -> PlannedMove | str | None:
        if self.folder is None:
            return None
        path = self.folder / name[:2] / f"{name}.json"
        try:
            entry = json.loads(path.read_text())
            # floats round-trip through JSON exactly, so the stored pair is compared bit for bit
            same = (
                entry["plan_key"] == self.key
                and np.array_equal(entry["q_from"], q_from)
                and np.array_equal(entry["q_to"], q_to)
            )
            if not same:
                return None
            if entry.get("blocked"):
                return BLOCKED
            return PlannedMove(
                int(entry["roll"]), np.array(entry["path"]), str(entry["planner"]), float(entry["motion_s"])
            )
        except (OSError, ValueError, KeyError, TypeError):
            return None  # absent, torn or foreign: planned again
