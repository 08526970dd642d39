"""Hostile command lines: checked before any episode, one line and exit 2, nothing left on disk."""

import json
import os
import signal
import stat

import numpy as np
import pytest

from ctgym.cli import main
from ctgym.config import load_config
from ctgym.errors import RobotError
from ctgym.robot import RobotCell
from ctgym.robot.reachability import ReachabilityMap, reachability_map


@pytest.fixture(scope="module")
def cell():
    return RobotCell(load_config("tiny"))


def _tree(folder) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _run(tmp_path, *extra):
    return ["run", "--config", "tiny", "--sample", "paper-1", "--quiet", *extra]


CASES = {
    "negative seed": (lambda t: _run(t, "--seed", "-1", "--out", str(t / "o")), ["--seed", "-1"]),
    "text seed": (lambda t: _run(t, "--seed", "one", "--out", str(t / "o")), ["--seed", "'one'"]),
    "zero budget": (lambda t: _run(t, "--budget", "0", "--out", str(t / "o")), ["--budget", ">= 1"]),
    "empty out": (lambda t: _run(t, "--out", ""), ["--out", "empty"]),
    "out under a file": (lambda t: _run(t, "--out", str(t / "file.txt" / "o")), ["file.txt", "is a file"]),
    "out under /proc": (lambda t: _run(t, "--out", "/proc/ctgym-run"), ["/proc", "cannot create"]),
    "force onto a file": (lambda t: _run(t, "--force", "--out", str(t / "file.txt")), ["not a folder"]),
    "force onto a foreign folder": (lambda t: _run(t, "--force", "--out", str(t / "mine")), ["not written by ctgym"]),
    "existing without force": (lambda t: _run(t, "--out", str(t / "mine")), ["exists", "--force"]),
    "empty config file": (lambda t: ["run", "--config", str(t / "empty.yaml"), "--out", str(t / "o")], ["empty"]),
    "nside 0": (lambda t: ["reachability", "--nside", "0", "--out", str(t / "r")], ["--nside", "between 1 and 256"]),
    "nside 100000": (lambda t: ["reachability", "--nside", "100000", "--out", str(t / "r")], ["--nside", "100000"]),
}


@pytest.mark.parametrize("argv, words", CASES.values(), ids=CASES.keys())
def test_bad_command_line_exits_2_and_leaves_nothing(argv, words, tmp_path, refused_cleanly):
    (tmp_path / "file.txt").write_text("keep me")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    (tmp_path / "empty.yaml").write_text("")
    refused_cleanly(argv(tmp_path), words, tmp_path)
    assert (tmp_path / "file.txt").read_text() == "keep me"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_parent_is_refused_before_the_episode(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(_run(tmp_path, "--out", str(ro / "o"))) == 2
        assert "cannot create" in capsys.readouterr().err
    finally:
        ro.chmod(0o755)


def test_sigterm_while_writing_leaves_no_folder_and_a_run_uses_the_umask(tmp_path, monkeypatch):
    import ctgym.plots
    from ctgym.run import run_episode

    real = ctgym.plots.slices_figure
    monkeypatch.setattr(ctgym.plots, "slices_figure", lambda *a, **k: os.kill(os.getpid(), signal.SIGTERM))
    with pytest.raises(SystemExit) as exc:
        run_episode(config="tiny", sample="paper-1", out_dir=tmp_path / "o", budget=1, progress=False)
    assert exc.value.code == 128 + signal.SIGTERM
    assert _tree(tmp_path) == []  # no hidden .o.run.XXXX folder
    monkeypatch.setattr(ctgym.plots, "slices_figure", real)
    old = os.umask(0o022)
    try:
        run_episode(config="tiny", sample="paper-1", out_dir=tmp_path / "a" / "o", budget=1, progress=False)
    finally:
        os.umask(old)
    for folder in (tmp_path / "a", tmp_path / "a" / "o"):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o755
    report = json.loads((tmp_path / "a" / "o" / "report.json").read_text())
    assert report["totals"]["acquired"] >= 1
    # --force replaces a folder ctgym run wrote, and leaves no old copy beside it
    run_episode(config="tiny", sample="paper-1", out_dir=tmp_path / "a" / "o", budget=1, progress=False, force=True)
    assert sorted(os.listdir(tmp_path / "a")) == ["o"]


@pytest.mark.parametrize(
    "content", [b"", b"garbage, not a zip", b"PK\x03\x04"], ids=["zero bytes", "garbage", "truncated"]
)
def test_corrupt_reachability_cache_is_recomputed(content, tmp_path, cell):
    first = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(content)
    with pytest.raises(RobotError, match="not a readable reachability map"):
        ReachabilityMap.load(path)
    again = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    assert np.array_equal(again.reachable, first.reachable)
    assert ReachabilityMap.load(path).key == first.key  # rewritten, readable
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_nside_bound_in_the_library(cell, tmp_path):
    with pytest.raises(RobotError, match="nside must be an integer from 1 to 256, got 100000"):
        reachability_map(cell, 100000, cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []
