"""The ctgym command: help, version, samples, errors as one line with exit code 2, and ``run``."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ctgym.cli import main
from ctgym.metrics import METRIC_NAMES


def _no_constant(name):
    raise ValueError(f"report.json holds {name}, which strict JSON parsers reject")


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("samples", "run", "reachability"):
        assert cmd in out


def test_version_prints_the_package_version(capsys, monkeypatch):
    import importlib.metadata

    import ctgym

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ctgym {importlib.metadata.version('ctgym')}"
    assert importlib.metadata.version("ctgym") == ctgym.__version__  # pyproject.toml and the package agree

    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)  # run from a checkout
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.strip() == f"ctgym {ctgym.__version__}"


def test_samples_and_materials(capsys):
    assert main(["samples"]) == 0
    out = capsys.readouterr().out
    assert "paper-1" in out and "paper-2" in out
    assert main(["samples", "--materials"]) == 0
    out = capsys.readouterr().out
    for name in ("air", "pom", "aluminium", "pmma", "steel"):
        assert name in out


def test_bad_config_is_one_line_exit_2(capsys):
    assert main(["run", "--config", "no-such-config", "--out", "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ctgym: error:") and "no-such-config" in err[0]


def test_run_says_when_the_segmentation_stays_empty(tmp_path, capsys):
    """paper-2's 1 mm plate is a sixth of a 6.25 mm voxel of tiny's loop grid: nothing is
    segmented, every score is 0, and the summary says why the sampler chose like random."""
    out = tmp_path / "ep"
    assert main(["run", "--config", "tiny", "--sample", "paper-2", "--out", str(out), "--seed", "3", "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["totals"]["segmented_voxels"] == 0
    assert all(p["score"] in (0, None) for p in report["poses"])
    assert "note: the segmentation of the loop reconstruction stayed empty" in capsys.readouterr().out


def test_bad_sample_and_policy_are_one_line_exit_2(tmp_path, capsys):
    assert main(["run", "--config", "tiny", "--sample", "paper-9", "--out", str(tmp_path / "a")]) == 2
    assert "paper-9" in capsys.readouterr().err
    assert main(["run", "--config", "tiny", "--policy", "clever", "--out", str(tmp_path / "b")]) == 2
    assert "clever" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_run_writes_every_output_and_refuses_to_overwrite(tmp_path, capsys, monkeypatch, html_matches_markdown):
    out = tmp_path / "ep"
    assert main(["run", "--config", "tiny", "--sample", "paper-1", "--out", str(out), "--seed", "3", "--quiet"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {
        "report.json",
        "trajectory.png",
        "slices.png",
        "recon.npy",
        "geometry.npy",
        "joints.csv",
        "scores.fits",
        "episode.md",
        "episode.html",
    } <= names
    assert "episode.png" not in names and "render" not in json.loads((out / "report.json").read_text())
    page = html_matches_markdown(out / "episode.md", out / "episode.html")
    assert [alt for alt, _ in page.images] == [
        "Mollweide map of the dense sphere coloured by score, acquired poses marked",
        "three orthogonal slices of the final reconstruction",
    ]
    report = json.loads((out / "report.json").read_text(), parse_constant=_no_constant)  # strict JSON
    n = report["totals"]["acquired"]
    assert n == np.load(out / "geometry.npy").shape[0] and np.load(out / "geometry.npy").shape[1] == 12
    assert len((out / "joints.csv").read_text().strip().splitlines()) == n + 1
    assert np.load(out / "recon.npy").shape == (16, 16, 16)
    assert np.isfinite(report["quality"]["rmse"])
    assert report["totals"]["segmented_voxels"] > 0 and "note:" not in capsys.readouterr().out
    for name in METRIC_NAMES:  # a figure or null with its reason
        value = report["quality"][name]
        assert (value is None) == (name in report["quality"]["missing"]), name
        assert value is None or np.isfinite(value)
    import healpy as hp

    assert hp.read_map(str(out / "scores.fits")).size == 48
    assert main(["run", "--config", "tiny", "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    # again with --render, where MuJoCo cannot render (as without MUJOCO_GL=egl or osmesa)
    from ctgym.errors import RobotError
    from ctgym.robot import RobotCell

    why = "no OpenGL backend: set MUJOCO_GL=egl or osmesa; rendering is optional (test)"

    def no_gl(self, *args, **kwargs):
        raise RobotError(why)

    monkeypatch.setattr(RobotCell, "render", no_gl)
    argv = ["run", "--config", "tiny", "--out", str(out), "--seed", "3", "--quiet", "--force", "--render"]
    assert main(argv) == 0
    again = json.loads((out / "report.json").read_text())
    assert [p["pixel"] for p in again["poses"]] == [p["pixel"] for p in report["poses"]]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    assert again["render"] == {"arm_panel": False, "why": why}
    assert "note: episode.png has no arm panel: no OpenGL backend: set MUJOCO_GL=egl" in capsys.readouterr().out
    page = html_matches_markdown(out / "episode.md", out / "episode.html")
    assert page.images[0][0] == "the episode: score map, final reconstruction, arm"
    assert "The arm is not shown: no OpenGL backend" in (out / "episode.md").read_text()


def test_render_draws_the_arm_where_egl_works(tmp_path):
    """``--render`` with MuJoCo on EGL: episode.png holds the arm, and nothing says it is missing."""
    out = tmp_path / "ep"
    args = ["run", "--config", "tiny", "--sample", "paper-1", "--budget", "4", "--quiet", "--render"]
    env = dict(os.environ, MUJOCO_GL="egl")  # MuJoCo picks its GL backend at import: a fresh process
    proc = subprocess.run(
        [sys.executable, "-m", "ctgym.cli", *args, "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    render = json.loads((out / "report.json").read_text())["render"]
    if not render["arm_panel"]:
        assert f"note: episode.png has no arm panel: {render['why']}" in proc.stdout
        pytest.skip(f"MuJoCo cannot render the arm here: {render['why']}")
    assert render == {"arm_panel": True, "why": None} and "no arm panel" not in proc.stdout
    from matplotlib.image import imread

    picture = imread(out / "episode.png")
    assert picture.ndim == 3 and picture.shape[1] > 2.9 * picture.shape[0]  # three panels: about 3.1, two: 2.4


def test_reachability_writes_fits_and_png(tmp_path, monkeypatch, capsys):
    import healpy as hp

    monkeypatch.setenv("CTGYM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "reach"
    assert main(["reachability", "--config", "tiny", "--nside", "1", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    fits = sorted(out.glob("*.fits"))
    assert len(fits) == 1 and sorted(out.glob("*.png"))
    reachable = hp.read_map(str(fits[0]), field=0)
    assert reachable.size == 12
    assert summary["reachable_fraction"] == pytest.approx(float(np.mean(reachable > 0.5)))


_PLAYED = {
    "inverse-power": ("InversePowerSampler", {"r_deg": 30.0, "s": 20.0}),  # tiny's sphere section
    "max-absorption": ("MaxAbsorptionSampler", {"r_deg": 30.0, "s": 20.0}),
    "whole-sphere": ("WholeSphere", {"nside": 1, "budget": 11}),  # tiny's tour, thinned to the budget
    "random": ("RandomPoses", {}),
    "circular": ("Circular", {"n_views": None, "tilt_deg": 0.0, "budget": 11}),
    "greedy": ("GreedyMinScore", {"random_ties": True}),
}


def test_every_registered_policy_runs_and_is_recorded_as_played(tmp_path):
    from ctgym.baselines import POLICIES

    assert set(_PLAYED) == set(POLICIES)
    for name, (cls, params) in _PLAYED.items():
        out = tmp_path / name
        args = ["run", "--config", "tiny", "--sample", "paper-1", "--policy", name, "--budget", "11"]
        args += ["--out", str(out), "--quiet"]
        assert main(args) == 0, name
        report = json.loads((out / "report.json").read_text())
        assert report["policy"] == {"name": name, "class": cls, "params": {**params, "deterministic": False}}
        assert report["totals"]["acquired"] == 11
