"""``ctgym benchmark`` end to end on ``tiny``: CSV and report parsed back (Markdown and HTML),
resume, equal budgets, bad names, and the Ray executor against the local one."""

from __future__ import annotations

import csv
import json
import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

import ctgym.benchmark.executors as executors
import ctgym.benchmark.store as store
from ctgym.benchmark import ray_available
from ctgym.benchmark.core import expand_samples
from ctgym.benchmark.store import TIMING_COLUMNS
from ctgym.cli import main
from ctgym.document import to_markdown
from ctgym.samples import SPLITS, get_sample, sample_names

ARGS = ["--config", "tiny", "--policies", "inverse-power,random", "--samples", "paper-1", "--seeds", "1"]
ARGS += ["--budget", "12", "--quiet"]


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def counted(monkeypatch):
    """Count the episodes the local executor runs (in this process: ``--workers 1``)."""
    calls = []
    real = executors.run_task

    def run_task(task):
        calls.append(task)
        return real(task)

    monkeypatch.setattr(executors, "run_task", run_task)
    return calls


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "local"
    assert main(["benchmark", *ARGS, "--workers", "1", "--out", str(out)]) == 0
    return out


def test_benchmark_writes_csv_report_and_figures(local_run, html_matches_markdown):
    rows = _rows(local_run / "results.csv")
    assert [(r["policy"], r["sample"], r["seed"]) for r in rows] == [
        ("inverse-power", "paper-1", "0"),
        ("random", "paper-1", "0"),
    ]
    for r in rows:
        assert r["budget"] == "12" and r["n_acquired"] == "12"
        assert int(r["n_attempted"]) >= 12 and float(r["measurement_time_s"]) > 0 and float(r["compute_time_s"]) > 0
        assert "nan" not in ",".join(r.values()).lower()
    played = {r["policy"]: (r["policy_class"], json.loads(r["policy_params"])) for r in rows}
    assert played["inverse-power"] == ("InversePowerSampler", {"r_deg": 30.0, "s": 20.0, "deterministic": False})
    assert played["random"][0] == "RandomPoses"
    for name in ("rmse", "psnr", "ssim", "streak", "gradient_profile_1", "gradient_profile_2", "gradient_profile_3"):
        if name in rows[0]:  # the metrics of ctgym.metrics
            assert all(r[name] == "" or float(r[name]) == float(r[name]) for r in rows)
    report = (local_run / "report.md").read_text()
    assert "## paper-1" in report and "`inverse-power`" in report and "`random`" in report
    assert "nan" not in report.lower()
    table = [line for line in report.splitlines() if line.startswith("| figure |")]
    assert table == ["| figure | `inverse-power` | `random` |"] * 2  # paper-1's and the anytime figures
    for path in local_run.rglob("*.json"):
        _strict(path.read_text())
    names = {"trajectories_paper-1.png", "profiles_paper-1.png", "anytime.png"}
    assert {p.name for p in (local_run / "figures").iterdir()} == names
    page = html_matches_markdown(local_run / "report.md", local_run / "report.html")
    alts = ["trajectories on paper-1", "slices and line profiles on paper-1"]
    alts += ["loop quality_ref against measurement time"]
    assert [alt for alt, _ in page.images] == alts
    assert len(page.tables) == 3  # the episodes, paper-1's and the anytime figures
    assert not [p for p in local_run.rglob(".*")]  # no temporary left
    umask = os.umask(0)
    os.umask(umask)
    for path in local_run.rglob("*"):  # the umask's modes, as ctgym run's
        assert stat.S_IMODE(path.stat().st_mode) == (0o777 if path.is_dir() else 0o666) & ~umask, path


_BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def test_report_html_renders_in_headless_chromium(local_run, tmp_path):
    """The first screen of report.html in headless Chromium: a 1280 x 900 picture that is not
    blank. With CTGYM_DOCS_SCREENSHOT=1 it is kept as docs/images/report.png."""
    browser = next((shutil.which(b) for b in _BROWSERS if shutil.which(b)), None)
    if browser is None:
        pytest.skip(f"no headless Chromium on PATH (looked for {', '.join(_BROWSERS)})")
    shot = tmp_path / "report.png"
    argv = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1280,900"]
    argv += [f"--screenshot={shot}", (local_run / "report.html").as_uri()]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=180, check=False)
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    from matplotlib.image import imread

    picture = imread(shot)
    assert picture.shape[:2] == (900, 1280)
    assert picture[..., :3].std() > 0.05  # text and tables, not an empty page
    if os.environ.get("CTGYM_DOCS_SCREENSHOT") == "1":
        shutil.copy(shot, Path(__file__).resolve().parents[2] / "docs" / "images" / "report.png")


def test_resume_skips_finished_episodes(local_run, counted, capsys):
    episodes = sorted((local_run / "episodes").glob("*.json"))
    assert len(episodes) == 2
    mtimes = [os.stat(p).st_mtime_ns for p in episodes]
    assert main(["benchmark", *ARGS, "--workers", "1", "--out", str(local_run)]) == 0
    assert counted == [] and "0 run, 2 already finished" in capsys.readouterr().out
    assert [os.stat(p).st_mtime_ns for p in episodes] == mtimes
    # an episode that did not finish (no record) is the only one run again
    random_episode = next(p for p in episodes if p.name.startswith("random"))
    before = _rows(local_run / "results.csv")
    random_episode.unlink()
    assert main(["benchmark", *ARGS, "--workers", "1", "--out", str(local_run)]) == 0
    assert [t.policy for t in counted] == ["random"]
    after = _rows(local_run / "results.csv")
    strip = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in (*before, *after)]
    assert strip[:2] == strip[2:]  # same seed, same episode


def test_an_episode_whose_volume_is_missing_is_run_again(local_run, counted, capsys):
    """A record without its reconstruction (interrupted between the two writes, or the volume
    lost) is not a finished episode: resuming runs it again and writes both."""
    volume = next((local_run / "episodes").glob("inverse-power--*.npy"))
    volume.unlink()
    assert main(["benchmark", *ARGS, "--workers", "1", "--out", str(local_run)]) == 0
    assert [t.policy for t in counted] == ["inverse-power"] and "1 run, 1 already finished" in capsys.readouterr().out
    assert volume.is_file()


def test_an_episode_interrupted_between_its_two_files_is_not_finished(tmp_path, counted, monkeypatch):
    """Interrupt the benchmark after the first of an episode's two files is written, whichever
    it is: the resumed benchmark runs that episode again."""
    out = tmp_path / "interrupted"
    args = ["benchmark", *[a if a != "inverse-power,random" else "random" for a in ARGS], "--workers", "1"]
    real, writes = store.write_atomic, []

    def interrupt_second_episode_file(path, data):
        if Path(path).parent.name == "episodes":
            writes.append(Path(path).suffix)
            if len(writes) == 2:
                raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr(store, "write_atomic", interrupt_second_episode_file)
    assert main([*args, "--out", str(out)]) == 130
    assert len(list((out / "episodes").iterdir())) == 1  # one of the record and the volume
    monkeypatch.setattr(store, "write_atomic", real)
    counted.clear()
    assert main([*args, "--out", str(out)]) == 0
    assert [t.policy for t in counted] == ["random"]
    assert sorted(p.suffix for p in (out / "episodes").iterdir()) == [".json", ".npy"]
    assert len(_rows(out / "results.csv")) == 1


def test_rerun_with_other_arguments_is_refused(local_run, counted, capsys):
    args = [a if a != "12" else "13" for a in ARGS]
    assert main(["benchmark", *args, "--out", str(local_run)]) == 2
    err = capsys.readouterr().err
    assert "budget" in err and "12" in err and "13" in err and counted == []


def test_bad_names_fail_at_once_listing_valid_ones(tmp_path, counted, capsys):
    out = tmp_path / "bad"
    base = ["benchmark", "--config", "tiny", "--out", str(out), "--quiet"]
    assert main([*base, "--policies", "inverse-power,clever", "--samples", "paper-1"]) == 2
    err = capsys.readouterr().err
    assert "clever" in err and "inverse-power, max-absorption, whole-sphere, random, circular, greedy, ppo:PATH" in err
    assert main([*base, "--policies", "random", "--samples", "paper-1,paper-9"]) == 2
    err = capsys.readouterr().err
    assert "paper-9" in err and "paper-1" in err and "paper-2" in err
    assert main([*base, "--policies", "random", "--samples", "paper-1", "--metrics", "sharpness"]) == 2
    err = capsys.readouterr().err
    assert "sharpness" in err and "allowed" in err
    assert main([*base, "--policies", "inverse-power:q=3", "--samples", "paper-1"]) == 2
    assert "r=, s=" in capsys.readouterr().err
    assert main([*base, "--policies", "random", "--sweep", "r=5,10"]) == 2
    assert "s=LIST" in capsys.readouterr().err
    assert main([*base, "--policies", "random", "--samples", "random:train"]) == 2  # 100,000 members
    err = capsys.readouterr().err
    assert "more than 1000" in err and "random:train" in err and "random:test:0-19" in err
    assert main([*base, "--policies", "random", "--samples", "random:test:0-2,random:test:2"]) == 2
    assert "named twice" in capsys.readouterr().err
    assert main([*base, "--policies", "random", "--samples", "random:test:5-2"]) == 2
    assert "5-2 is empty" in capsys.readouterr().err
    assert counted == [] and not out.exists()


def test_sample_sets_stand_for_their_members_by_split_index():
    names = expand_samples(["paper-1", "random:test:3-5", "random:val:0", "random:7"])
    assert names == ["paper-1", "random:test:3", "random:test:4", "random:test:5", "random:val:0", "random:7"]
    # a member name is the same sample as its canonical seed name
    for member, canonical in zip(names[1:4], sample_names("random:test:3-5"), strict=True):
        assert get_sample(member).key == get_sample(canonical).key
    assert sample_names("random:5000000", by_member=True) == ["random:5000000"]  # a seed in no split
    val = expand_samples(["random:val"])
    assert len(val) == len(SPLITS["val"]) and val[0] == "random:val:0" and val[-1] == f"random:val:{len(val) - 1}"


def test_whole_sphere_budget_gives_every_policy_the_tours_images(tmp_path):
    out = tmp_path / "ws"
    args = ["benchmark", "--config", "tiny", "--policies", "whole-sphere:nside=2,random", "--samples", "paper-2"]
    assert (
        main([*args, "--seeds", "1", "--budget", "whole-sphere", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    )
    ws, rnd = _rows(out / "results.csv")
    assert ws["policy"] == "whole-sphere:nside=2" and rnd["policy"] == "random"
    # the tour acquired every reachable pixel it has; random gets exactly as many images
    assert int(ws["n_acquired"]) > int(ws["n_scout"])
    assert ws["budget"] == ws["n_acquired"] == rnd["budget"] == rnd["n_acquired"]
    assert json.loads(ws["policy_params"])["budget"] is None  # the whole tour, not thinned
    assert "budget: what the whole-sphere tour acquires" in (out / "report.md").read_text()


def test_ray_executor_without_ray_says_how_to_install(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(executors, "ray_available", lambda: False)
    assert main(["benchmark", *ARGS, "--executor", "ray", "--out", str(tmp_path / "r")]) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err


@pytest.mark.ray
@pytest.mark.slow  # Ray's start and two fresh workers: minutes on 2 cores; CI runs Ray in tests/agents/test_tune.py
@pytest.mark.skipif(not ray_available(), reason="Ray is not installed (pip install -e '.[ray]')")
def test_ray_executor_matches_local(local_run, tmp_path):
    out = tmp_path / "ray"
    assert main(["benchmark", *ARGS, "--executor", "ray", "--workers", "2", "--out", str(out)]) == 0
    local, remote = _rows(local_run / "results.csv"), _rows(out / "results.csv")
    assert len(local) == len(remote) == 2
    for a, b in zip(local, remote, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING_COLUMNS} == {
            k: v for k, v in b.items() if k not in TIMING_COLUMNS
        }
    # resumed the same way: a rerun on Ray runs nothing
    assert main(["benchmark", *ARGS, "--executor", "ray", "--workers", "2", "--out", str(out)]) == 0


def test_sweep_runs_the_grid_on_sample_1(tmp_path):
    out = tmp_path / "sweep"
    args = ["benchmark", "--config", "tiny", "--sweep", "r=20,40", "s=5,20", "--budget", "11", "--workers", "1"]
    assert main([*args, "--quiet", "--out", str(out)]) == 0
    rows = _rows(out / "results.csv")
    assert [r["policy"] for r in rows] == [f"inverse-power:r={r}:s={s}" for r in (20, 40) for s in (5, 20)]
    assert {r["sample"] for r in rows} == {"paper-1"}
    assert [(json.loads(r["policy_params"])["r_deg"], json.loads(r["policy_params"])["s"]) for r in rows] == [
        (20.0, 5.0),
        (20.0, 20.0),
        (40.0, 5.0),
        (40.0, 20.0),
    ]
    report = (out / "report.md").read_text()
    assert "## Hyperparameter sweep on paper-1" in report and "![sweep](figures/sweep.png)" in report
    assert len([line for line in report.splitlines() if line.startswith(("| 20 |", "| 40 |"))]) == 4
    assert (out / "figures" / "sweep.png").stat().st_size > 0


def test_samples_table_pairs_each_sample_against_the_sampler():
    """Over the samples, each sample counts once, and the change against the sampler is the mean
    of the per-sample ratios (paired), not the ratio of the means."""
    from ctgym.benchmark.report import _samples_table

    def rec(rmse, minutes):
        return {"metrics": {"rmse": rmse}, "measurement_time_s": 60 * minutes}

    by = {
        ("inverse-power", "a"): [rec(1.0, 2.0), rec(1.0, 2.0)],
        ("inverse-power", "b"): [rec(2.0, 4.0)],
        ("random", "a"): [rec(1.1, 1.0)],
        ("random", "b"): [rec(1.6, 3.0), rec(2.0, 3.0)],  # mean 1.8: -10 %
    }
    lines = to_markdown(_samples_table(["inverse-power", "random"], by, ["a", "b"], ["rmse"])).splitlines()
    rows = {line.split(" | ")[0]: line for line in lines if line.startswith("| ")}
    # sampler: 1.5 over the samples; random: 1.45; paired ratios +10 % and -10 %: mean 0, and a
    # 95 % half width of t(0.975, 1) * sd / sqrt(2) = 12.706 * 0.1414 / 1.414 = 127.1 %
    assert rows["| rmse"] == ("| rmse | 1.5 [-4.853, 7.853] | 1.45 [-2.997, 5.897] (+0.0 % [-127.1, +127.1]) |"), rows[
        "| rmse"
    ]
    assert "(-37.5 %" in rows["| measurement_time_min"]  # (1/2 - 1 + 3/4 - 1) / 2


@pytest.mark.parametrize(
    "policies",
    [
        ["random", "greedy", "inverse-power"],
        ["random", "inverse-power", "greedy"],
        ["max-absorption", "inverse-power:r=10:s=20", "random"],
    ],
)
def test_samples_table_pairs_against_the_sampler_wherever_it_is_listed(policies):
    from ctgym.benchmark.report import _samples_table

    def rec(rmse):
        return {"metrics": {"rmse": rmse}, "measurement_time_s": 60.0}

    sampler = next(p for p in policies if p.startswith("inverse-power"))
    others = [p for p in policies if p != sampler]
    by = {(sampler, "a"): [rec(1.0)], (sampler, "b"): [rec(2.0)]}
    by.update({(others[0], "a"): [rec(1.2)], (others[0], "b"): [rec(2.4)]})  # +20 % on both
    by.update({(others[1], "a"): [rec(0.9)], (others[1], "b"): [rec(1.8)]})  # -10 % on both
    lines = to_markdown(_samples_table(policies, by, ["a", "b"], ["rmse"])).splitlines()
    assert f"against `{sampler}`" in lines[0]
    (row,) = [line for line in lines if line.startswith("| rmse |")]
    cells = dict(zip(policies, row.strip("| ").split(" | ")[1:], strict=True))
    assert "%" not in cells[sampler]
    assert cells[others[0]].endswith("(+20.0 % [+20.0, +20.0])")
    assert cells[others[1]].endswith("(-10.0 % [-10.0, -10.0])")


def test_max_absorption_benchmarks_against_the_sampler_listed_last(tmp_path, html_matches_markdown):
    """The inverted sampler runs through the benchmark on a sample set, its rows record the
    class that played, and the report pairs every policy against the sampler listed last, in
    its table and in the figure of the paired changes."""
    out = tmp_path / "worst"
    args = ["benchmark", "--config", "tiny", "--policies", "random,max-absorption,inverse-power", "--seeds", "1"]
    args += ["--samples", "random:test:0-1", "--budget", "11", "--workers", "1", "--quiet", "--out", str(out)]
    assert main(args) == 0
    rows = _rows(out / "results.csv")
    assert [(r["policy"], r["sample"]) for r in rows] == [
        (p, s) for p in ("random", "max-absorption", "inverse-power") for s in ("random:test:0", "random:test:1")
    ]
    played = {r["policy"]: (r["policy_class"], json.loads(r["policy_params"])) for r in rows}
    assert played["max-absorption"] == ("MaxAbsorptionSampler", {"r_deg": 30.0, "s": 20.0, "deterministic": False})
    report = (out / "report.md").read_text()
    assert "The change (in parentheses) is against `inverse-power`, paired by sample" in report
    section = report.split("## Over the samples")[1].split("\n## ")[0]
    (row,) = [line for line in section.splitlines() if line.startswith("| rmse |")]
    random_cell, worst_cell, sampler_cell = row.strip("| ").split(" | ")[1:]
    assert "%" in random_cell and "%" in worst_cell and "%" not in sampler_cell
    assert "![changes against inverse-power, paired by sample](figures/paired_changes.png)" in section
    page = html_matches_markdown(out / "report.md", out / "report.html")
    assert "changes against inverse-power, paired by sample" in [alt for alt, _ in page.images]


def test_tasks_that_differ_after_a_dot_keep_their_own_files(tmp_path):
    """Specs hold dots (a trained agent's .zip, a decimal parameter): each task still has its
    own record and volume, and a record is only ever read back for its own task."""
    import numpy as np

    from ctgym.benchmark.episode import EpisodeTask
    from ctgym.benchmark.store import read_episode, read_volume, write_episode

    tasks = [
        EpisodeTask("ppo:agents/pretrained/model.zip", "random:test:0", 0, 120, "fast"),
        EpisodeTask("ppo:agents/pretrained/model.zip", "random:test:1", 0, 120, "fast"),
        EpisodeTask("inverse-power:r=7.5:s=20", "paper-1", 0, 120, "fast"),
        EpisodeTask("inverse-power:r=7.5:s=30", "paper-1", 0, 120, "fast"),
    ]
    for i, task in enumerate(tasks):
        write_episode(tmp_path, task, {"task": task.as_dict(), "i": i}, np.full((2, 2, 2), i, np.float32))
    assert len(list((tmp_path / "episodes").glob("*.json"))) == len(tasks)
    for i, task in enumerate(tasks):
        assert read_episode(tmp_path, task)["i"] == i
        assert float(read_volume(tmp_path, task)[0, 0, 0]) == i
