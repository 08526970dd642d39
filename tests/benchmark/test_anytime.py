"""The benchmark's anytime curves on ``tiny``: the record's loop ``quality_ref`` against
measurement time (one point per update, the env's own figures), the report's figure and table
(the time-averaged figure by hand), ``--budget-curve`` against runs with those budgets, its bad
values refused before anything is written, and records without a curve still reported."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

import ctgym.benchmark.executors as executors
from ctgym.benchmark.anytime import normalised_auc, values_at
from ctgym.benchmark.episode import EpisodeTask, run_task
from ctgym.cli import main
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv

BUDGET = 13  # tiny's scout scan acquires 10 images on paper-1: 3 loop images
CURVE = (11, 12)
ARGS = ["benchmark", "--config", "tiny", "--policies", "inverse-power,greedy", "--samples", "paper-1"]
ARGS += ["--budget", str(BUDGET), "--budget-curve", ",".join(map(str, CURVE)), "--workers", "1", "--quiet"]


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _records(out) -> dict[str, dict]:
    records = [_strict(p.read_text()) for p in sorted((out / "episodes").glob("*.json"))]
    return {r["policy"]: r for r in records}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The benchmark's folder, and per episode (by policy) the info of every env step it took."""
    out = tmp_path_factory.mktemp("anytime") / "bench"
    steps: dict[str, list[dict]] = {}
    real_task, real_step = executors.run_task, RoboticCTEnv.step
    current: list[list[dict]] = []

    def run_task_spy(task):
        current.append(steps.setdefault(task.policy, []))
        return real_task(task)

    def step_spy(env, action):
        result = real_step(env, action)
        current[-1].append(result[-1])
        return result

    with pytest.MonkeyPatch.context() as mp:  # --workers 1 runs every episode in this process
        mp.setattr(executors, "run_task", run_task_spy)
        mp.setattr(RoboticCTEnv, "step", step_spy)
        assert main([*ARGS, "--out", str(out)]) == 0
    return out, steps


def test_the_curve_has_one_point_per_acquisition_and_ends_at_the_loops_last_figure(run):
    out, steps = run
    records = _records(out)
    assert set(records) == {"inverse-power", "greedy"}
    for policy, r in records.items():
        curve = r["anytime"]
        assert curve["update_every"] == 1
        # the scout scan's point, then one per loop image: every acquisition counted, scout included
        assert curve["images"] == list(range(r["n_scout"], r["n_acquired"] + 1))
        assert r["n_acquired"] == BUDGET and len(curve["time_s"]) == len(curve["quality_ref"]) == len(curve["images"])
        figures = [info["quality_ref"] for info in steps[policy] if "quality_ref" in info]
        assert curve["quality_ref"][1:] == figures  # each update's figure, as the env reported it
        assert curve["quality_ref"][-1] == figures[-1]
        acquired = [info["measurement_time_s"] for info in steps[policy] if "quality_ref" in info]
        assert curve["time_s"][1:] == acquired
        assert np.all(np.diff(curve["time_s"]) >= 0) and curve["time_s"][0] > 0
        assert curve["time_s"][-1] == r["measurement_time_s"]
        assert all(np.isfinite(curve["quality_ref"]))


def test_with_update_every_k_the_curve_holds_the_updates():
    task = EpisodeTask("greedy", "paper-1", 0, BUDGET, "tiny", overrides=(("env.update_every", 2),))
    record, _ = run_task(task)
    curve = record["anytime"]
    assert curve["update_every"] == 2
    # the scout's update, one after two loop images, and the last image's at the episode's end
    assert curve["images"] == [10, 12, 13] and record["n_scout"] == 10
    assert curve["time_s"][-1] == record["measurement_time_s"]


def test_every_json_parses_strictly(run):
    out, _ = run
    files = list(out.rglob("*.json"))
    assert len(files) == 3  # the manifest and two records
    for path in files:
        _strict(path.read_text())
    assert _strict((out / "benchmark.json").read_text())["budget_curve"] == list(CURVE)


def test_the_time_averaged_figure_of_a_known_curve():
    t = np.array([10.0, 20.0, 40.0, 50.0])
    q = np.array([0.2, 0.5, 0.6, 0.9])
    # 0.2 for 10 s, 0.5 for 20 s, 0.6 for 10 s, over the 40 s from the first point to the last
    assert normalised_auc(t, q) == pytest.approx((0.2 * 10 + 0.5 * 20 + 0.6 * 10) / 40)
    assert normalised_auc(np.array([7.0]), np.array([0.3])) == 0.3
    got = values_at(t, q, [5.0, 10.0, 39.9, 40.0, 50.0, 80.0])
    assert np.isnan(got[0]) and got[1:].tolist() == [0.2, 0.5, 0.6, 0.9, 0.9]


def _anytime_rows(report: str) -> dict[str, list[str]]:
    section = report.split("## Quality against measurement time", 1)[1].split("\n## ", 1)[0]
    rows = [line.strip("|").split("|") for line in section.splitlines() if line.startswith("| ")]
    header = [c.strip() for c in rows[0]]
    assert header == ["figure", "`inverse-power`", "`greedy`"]
    return {c[0].strip(): [x.strip() for x in c[1:]] for c in rows[1:]}


def test_the_report_draws_the_curves_and_tables_their_figures(run, html_matches_markdown):
    out, _ = run
    records = _records(out)
    report = (out / "report.md").read_text()
    assert "![loop quality_ref against measurement time](figures/anytime.png)" in report
    assert (out / "figures" / "anytime.png").read_bytes().startswith(b"\x89PNG")
    html_matches_markdown(out / "report.md", out / "report.html")
    rows = _anytime_rows(report)
    for i, policy in enumerate(("inverse-power", "greedy")):
        curve = records[policy]["anytime"]
        t, q = np.array(curve["time_s"]), np.array(curve["quality_ref"])
        assert rows["quality_ref_auc"][i].split()[0] == f"{normalised_auc(t, q):.4g}"
        at = values_at(t, q, records["inverse-power"]["measurement_time_s"])
        assert rows["quality_ref_at_sampler_time"][i].split()[0] == f"{at:.4g}"
    # the sampler at its own time: its last loop figure; greedy's change against it, paired
    assert rows["quality_ref_at_sampler_time"][0] == f"{records['inverse-power']['anytime']['quality_ref'][-1]:.4g}"
    assert re.search(r"\([+-]\d+\.\d %\)$", rows["quality_ref_auc"][1])
    # the figures at each budget of the curve are rows of the sample's table and CSV columns
    assert "| quality_ref@11 |" in report and "| quality_ref@12 |" in report
    assert "| rmse@11 |" not in report  # the truth's figures at the curve's budgets: the CSV's only
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert {"quality_ref@11", "rmse@11", "ssim_ref@12"} <= set(header)


def test_the_figures_at_a_budget_of_the_curve_are_those_of_a_run_with_that_budget(run):
    out, _ = run
    long = _records(out)["greedy"]
    for n in CURVE:
        short, _ = run_task(EpisodeTask("greedy", "paper-1", 0, n, "tiny"))
        assert short["n_acquired"] == n
        assert long["trajectory"]["loop"][: n - 10] == short["trajectory"]["loop"]
        figures = dict(short["metrics"])
        assert figures["quality_ref"] is not None
        assert {k: long["metrics"][f"{k}@{n}"] for k in figures} == pytest.approx(figures, abs=1e-9, nan_ok=False)
        assert long["anytime"]["quality_ref"][: len(short["anytime"]["quality_ref"])] == short["anytime"]["quality_ref"]


@pytest.mark.parametrize(
    ("curve", "words"),
    [
        ("0,12", ["budget curve", "positive", "0"]),
        ("12,11", ["ascending without repeats", "12,11"]),
        ("11,11", ["ascending without repeats"]),
        ("14", ["14 images is over the budget of 13", "allowed: 1 to 13"]),
        ("11,x", ["--budget-curve", "whole numbers"]),
        (",", ["--budget-curve", "e.g. 60,90,120"]),
    ],
)
def test_bad_budget_curves_are_refused_before_anything_is_written(tmp_path, refused_cleanly, curve, words):
    argv = [*ARGS, "--out", str(tmp_path / "bench")]
    argv[argv.index("--budget-curve") + 1] = curve
    refused_cleanly(argv, words, tmp_path)
    assert not (tmp_path / "bench").exists()


def test_metrics_at_the_curves_budgets_only(tmp_path, refused_cleanly):
    argv = [*ARGS, "--out", str(tmp_path / "bench"), "--metrics", "quality_ref@11,quality_ref@10"]
    refused_cleanly(argv, ["unknown metric(s) quality_ref@10", "quality_ref@12"], tmp_path)


@pytest.mark.parametrize("curve", [["--budget-curve", "11"], []])
def test_a_resume_with_another_curve_is_refused(run, refused_cleanly, curve):
    out, _ = run
    argv = [*ARGS[: ARGS.index("--budget-curve")], *curve, *ARGS[ARGS.index("--budget-curve") + 2 :]]
    refused_cleanly([*argv, "--out", str(out)], ["other arguments", "budget_curve", "[11, 12]"], out.parent)


def test_records_without_a_curve_are_left_out_with_a_note(run, tmp_path, counted_none):
    """A folder written before the curves (the sampler's record without one), and a known curve
    (greedy's): resuming rebuilds the report, the sampler's cells empty, greedy's by hand."""
    out = tmp_path / "bench"
    shutil.copytree(run[0], out)
    paths = {_strict(p.read_text())["policy"]: p for p in (out / "episodes").glob("*.json")}
    old = _strict(paths["inverse-power"].read_text())
    del old["anytime"]
    paths["inverse-power"].write_text(json.dumps(old))
    mine = _strict(paths["greedy"].read_text())
    mine["anytime"] = {"images": [10, 11, 12, 13], "time_s": [10.0, 20.0, 40.0, 50.0]}
    mine["anytime"].update({"quality_ref": [0.2, 0.5, 0.6, 0.9], "update_every": 1})
    paths["greedy"].write_text(json.dumps(mine))
    assert main([*ARGS, "--out", str(out)]) == 0
    assert counted_none == []
    report = (out / "report.md").read_text()
    assert "1 episode record(s) hold no anytime curve" in report
    rows = _anytime_rows(report)
    assert rows["quality_ref_auc"] == ["n/a", f"{(0.2 * 10 + 0.5 * 20 + 0.6 * 10) / 40:.4g}"]
    t = old["measurement_time_s"]
    expected = 0.2 if t < 20 else 0.5 if t < 40 else 0.6 if t < 50 else 0.9
    assert rows["quality_ref_at_sampler_time"] == ["n/a", f"{expected:.4g}"]


@pytest.fixture
def counted_none(monkeypatch):
    """The episodes the local executor runs (none, where every one is finished)."""
    calls = []
    real = executors.run_task
    monkeypatch.setattr(executors, "run_task", lambda task: (calls.append(task), real(task))[1])
    return calls


def test_a_budget_of_the_curve_past_the_episodes_images_has_no_figure_and_says_why():
    """An episode that acquired fewer images than a budget of the curve (it stopped, or the
    whole sphere's tour was shorter) has no figure there, the reason given, and its record is
    strict JSON."""
    record, _ = run_task(EpisodeTask("greedy", "paper-1", 0, 11, "tiny", curve=(11, 30)))
    assert record["n_acquired"] == 11
    assert record["metrics"]["quality_ref@11"] == record["metrics"]["quality_ref"]
    assert record["metrics"]["quality_ref@30"] is None
    assert record["metrics_missing"]["quality_ref@30"] == "the episode acquired 11 images, fewer than 30"
    assert {k for k in record["metrics"] if k.endswith("@30")} == {f"{k}@30" for k in record["metrics"] if "@" not in k}
    _strict(json.dumps(record, allow_nan=False))
