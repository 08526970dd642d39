"""Hostile measurement data sets: `ctgym dataset build` and `measurement_store=` refused before any
episode, one named error, nothing left behind; the data set never imports the environment."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import ctgym
from ctgym.acquisition import AcquisitionSession
from ctgym.config import load_config
from ctgym.dataset import FORMAT_FILE, MeasurementStore
from ctgym.dataset_build import build_dataset
from ctgym.errors import ConfigError, CtGymError


def _tree(folder) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture
def no_scan(monkeypatch):
    """A scout scan fails the test: the refusal came after simulating."""
    monkeypatch.setattr(AcquisitionSession, "scout", lambda self: pytest.fail("a sample was simulated"))


def _build(*extra):
    return ["dataset", "build", "--config", "tiny", "--samples", "paper-1", "--quiet", *extra]


BUILD_CASES = {
    "out a regular file": (lambda t: _build("--out", str(t / "file.txt")), ["file.txt", "not a folder"]),
    "out under a regular file": (lambda t: _build("--out", str(t / "file.txt" / "ds")), ["file.txt", "is a file"]),
    "out under /proc": (lambda t: _build("--out", "/proc/ctgym-ds"), ["/proc", "cannot create folders"]),
    "out under /sys": (lambda t: _build("--out", "/sys/ctgym-ds"), ["/sys", "cannot create folders"]),
    "out empty": (lambda t: _build("--out", ""), ["empty"]),
    "episodes 0": (lambda t: _build("--out", str(t / "ds"), "--episodes", "0"), ["--episodes", ">= 1", "got 0"]),
    "episodes -1": (lambda t: _build("--out", str(t / "ds"), "--episodes", "-1"), ["--episodes", ">= 1"]),
    "seed -1": (lambda t: _build("--out", str(t / "ds"), "--seed", "-1"), ["--seed", ">= 0"]),
}


@pytest.mark.parametrize(("argv", "words"), BUILD_CASES.values(), ids=BUILD_CASES.keys())
def test_a_bad_build_is_refused_before_any_sample_is_simulated(argv, words, tmp_path, refused_cleanly, no_scan):
    (tmp_path / "file.txt").write_text("keep me")
    refused_cleanly(argv(tmp_path), words, tmp_path)


@pytest.mark.parametrize("episodes", [0, -1, True, 1.5])
def test_build_dataset_refuses_episodes_below_one(episodes, tmp_path, no_scan):
    with pytest.raises(ConfigError, match=r"episodes must be an integer >= 1"):
        build_dataset("tiny", "paper-1", tmp_path / "ds", episodes=episodes, progress=False)
    assert not (tmp_path / "ds").exists()


def test_an_empty_sample_is_never_marked_built(tmp_path):
    store = MeasurementStore(tmp_path / "ds", load_config("tiny"))
    with pytest.raises(CtGymError, match="no measurement"):
        store.mark_built("paper-1", {"sample": "paper-1", "episodes": 0, "steps": 0})
    assert not store.is_built("paper-1") and not (store.folder / "paper-1" / "built.json").exists()


STORE_CASES = {
    "a regular file": (lambda t: t / "file.txt", ["measurement data set", "file.txt", "not a folder"]),
    "under a regular file": (lambda t: t / "file.txt" / "ds", ["measurement data set", "is a file"]),
    "under /proc": (lambda t: "/proc/ctgym-ds", ["measurement data set", "/proc", "cannot create folders"]),
    "empty": (lambda t: "", ["measurement data set", "empty"]),
}


@pytest.mark.parametrize(("store", "words"), STORE_CASES.values(), ids=STORE_CASES.keys())
def test_an_unusable_measurement_store_is_refused_at_make(store, words, tmp_path):
    (tmp_path / "file.txt").write_text("keep me")
    before = _tree(tmp_path)
    with pytest.raises(ConfigError) as refused:
        gym.make("ctgym/RoboticCT-v0", config="tiny", sample="paper-1", measurement_store=str(store(tmp_path)))
    for w in words:
        assert w in str(refused.value), str(refused.value)
    assert _tree(tmp_path) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_measurement_store_is_refused_at_make(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match="cannot create folders"):
            gym.make("ctgym/RoboticCT-v0", config="tiny", sample="paper-1", measurement_store=str(ro))
        with pytest.raises(ConfigError, match="cannot create folders"):
            build_dataset("tiny", "paper-1", ro / "ds", progress=False)
        assert not (ro / FORMAT_FILE).exists() and not (ro / "ds").exists()
    finally:
        ro.chmod(0o755)


def _imports(path: Path) -> set[str]:
    """Every module a source file imports, at any depth (lazy imports in functions included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_the_data_set_does_not_import_the_environment():
    """The environment uses the data set, not the other way round: ``ctgym.dataset`` imports neither
    ``ctgym.envs`` nor the build (which plays the env), lazily or not."""
    imported = _imports(Path(ctgym.__file__).parent / "dataset.py")
    assert not {m for m in imported if m.startswith(("ctgym.envs", "ctgym.dataset_build", "ctgym.agents"))}
    code = "import sys, ctgym.dataset; print(sorted(m for m in sys.modules if m.startswith('ctgym.envs.')))"
    env = {**os.environ, "PYTHONPATH": str(Path(ctgym.__file__).parents[1])}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
