"""The sampler's stopping rule (``inverse-power:stop=EPS``): the stop action once the loop's
``quality_ref`` gained less than EPS over the last 10 images, and its spec."""

from __future__ import annotations

import json

import numpy as np
import pytest
from ctgym.baselines import InversePowerSampler

from ctgym.config import load_config
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.errors import ConfigError
from ctgym.policies import build_policy, describe_policy, parse_policy

NPIX = 48


def _where_it_stops(history: list[tuple[int, float]], eps: float, window: int = 10) -> int | None:
    """The index into ``history`` ((n_acquired, quality_ref) of each update) after which the rule
    should stop: the first whose gain since the latest update at least ``window`` images earlier
    is below ``eps``."""
    for i, (n, q) in enumerate(history):
        before = [q0 for n0, q0 in history[:i] if n0 <= n - window]
        if before and q - before[-1] < eps:
            return i
    return None


def _observation(valid=None):
    valid = np.ones(NPIX, bool) if valid is None else valid
    return {"action_mask": valid.astype(np.float32), "score": np.full(NPIX, 0.5), "score_known": np.ones(NPIX)}


@pytest.mark.parametrize("k", [1, 3, 5])
def test_the_rule_fires_where_the_gain_over_the_last_ten_images_falls_below_eps(k):
    """A quality that rises fast, then slowly: the rule stops at the first update whose gain over
    at least 10 images (10 for K dividing 10, 12 for K = 3) falls below eps, never before."""
    rng = np.random.default_rng(k)
    ns = list(range(9, 80, k))  # the scout's 9 images, then an update every k images
    qs = 1 - 0.5 * np.exp(-0.08 * (np.array(ns) - 9)) + rng.normal(0, 1e-4, len(ns))
    history = list(zip(ns, qs.tolist(), strict=True))
    eps = 0.02
    expected = _where_it_stops(history, eps)
    assert expected is not None and expected > 10 // k  # not at its first chance
    policy = InversePowerSampler(rng=0, stop=eps)
    for i, (n, q) in enumerate(history):
        policy.observe({"n_acquired": n, "quality_ref": q})
        if k > 1 and i:  # between updates the infos carry no figure, and the decision stands
            policy.observe({"n_acquired": n + 1})
        action, _ = policy.predict(_observation())
        assert (action == NPIX) == (i >= expected), (i, expected)
        if action == NPIX:
            break
    # a new episode (fewer images than last seen) starts a new history: no stop at its start
    policy.observe({"n_acquired": 9, "quality_ref": 0.5})
    assert policy.predict(_observation())[0] < NPIX


def test_without_a_rule_or_a_figure_the_sampler_never_stops():
    plain = InversePowerSampler(rng=0)
    rule = InversePowerSampler(rng=0, stop=1.0)
    for n in range(9, 40):
        plain.observe({"n_acquired": n, "quality_ref": 0.5})
        rule.observe({"n_acquired": n})  # no quality_ref: nothing to decide on
        assert plain.predict(_observation())[0] < NPIX and rule.predict(_observation())[0] < NPIX
    assert plain.params() == {"r_deg": 5.0, "s": 20.0} and rule.params()["stop"] == 1.0


def test_the_rule_is_kept_per_environment_of_a_batch():
    policy = InversePowerSampler(rng=0, stop=0.01)
    for n in range(9, 21):
        policy.observe([{"n_acquired": n, "quality_ref": 0.5}, {"n_acquired": n, "quality_ref": 0.05 * n}])
    batch = {k: np.stack([v, v]) for k, v in _observation().items()}
    actions, _ = policy.predict(batch)
    assert actions[0] == NPIX and actions[1] < NPIX


def test_a_stop_spec_names_its_range_and_sets_the_stop_action():
    spec = parse_policy("inverse-power:stop=0.001")
    assert spec.text == "inverse-power:stop=0.001" and spec.overrides() == {"env.stop_action": True}
    assert parse_policy("inverse-power:stop=0.001:r=5").text == "inverse-power:r=5:stop=0.001"
    for bad in ("-0.1", "nan", "inf"):
        with pytest.raises(ConfigError, match=r"stop must be a finite number >= 0, got"):
            parse_policy(f"inverse-power:stop={bad}")
    with pytest.raises(ConfigError, match=r"stop=abc.*not a float"):
        parse_policy("inverse-power:stop=abc")
    with pytest.raises(ConfigError, match=r"max-absorption takes r=, s="):
        parse_policy("max-absorption:stop=0.1")
    cfg = load_config("tiny")
    with pytest.raises(ConfigError, match=r"needs the env's stop action: set env\.stop_action: true"):
        build_policy(spec, config=cfg, seed=0)
    policy = build_policy(spec, config=cfg.with_overrides(spec.overrides()), seed=0)
    assert policy.stop == 0.001
    assert describe_policy(policy, spec)["params"] == {"r_deg": 30.0, "s": 20.0, "stop": 0.001, "deterministic": False}
    with pytest.raises(ConfigError, match="stop must be"):
        InversePowerSampler(stop=-1)


def test_in_the_env_it_stops_where_the_recorded_quality_history_says(micro):
    """The sampler plays a MICRO episode with the stop action; the loop figures its infos
    recorded say, computed here, where it should have stopped: there, and nowhere before."""
    spec = parse_policy("inverse-power:stop=0.001")
    env = RoboticCTEnv(
        config="tiny", sample="paper-1", overrides={**micro, **spec.overrides(), "acquisition.budget": 40}
    )
    policy = build_policy(spec, config=env.config, seed=0)
    obs, info = env.reset(seed=0)
    policy.observe(info)
    history = [(info["n_acquired"], info["quality_ref"])]
    actions, done = [], False
    while not done:
        action, _ = policy.predict(obs)
        actions.append(int(action))
        obs, _, terminated, truncated, info = env.step(int(action))
        policy.observe(info)
        if "quality_ref" in info and not info["stopped"]:
            history.append((info["n_acquired"], info["quality_ref"]))
        done = terminated or truncated
    assert info["stopped"] and actions[-1] == env.action_space.n - 1 == NPIX
    assert NPIX not in actions[:-1]
    where = _where_it_stops(history, 0.001)
    assert where == len(history) - 1  # the last update before the stop, and no earlier one
    assert env.session.n_acquired == history[where][0] < env.config.acquisition.budget


def test_run_and_the_benchmark_record_an_episode_the_policy_stopped(micro, tmp_path):
    """``ctgym run`` and a benchmark episode of ``inverse-power:stop=0.001`` on MICRO: the env gets
    the stop action from the spec, the episode ends before the budget, the records say so."""
    from ctgym.benchmark.episode import EpisodeTask, run_task
    from ctgym.benchmark.store import csv_row
    from ctgym.run import run_episode

    config = load_config("tiny", {**micro, "acquisition.budget": 40})
    report = run_episode(
        config=config, policy="inverse-power:stop=0.001", sample="paper-1", out_dir=tmp_path / "run", progress=False
    )
    totals = report["totals"]
    assert totals["stopped"] is True and totals["budget"] == 40 and totals["acquired"] < 40
    assert json.loads((tmp_path / "run" / "report.json").read_text())["totals"] == totals
    assert (
        "| images acquired | " + f"{totals['acquired']} of a budget of 40 |"
        in (tmp_path / "run" / "episode.md").read_text()
    )
    task = EpisodeTask("inverse-power:stop=0.001", "paper-1", 0, 40, "tiny", tuple(micro.items()))
    record, _ = run_task(task)
    assert record["stopped"] is True and record["n_acquired"] == totals["acquired"] < record["budget"] == 40
    assert csv_row(record, [])["stopped"] is True
    plain, _ = run_task(EpisodeTask("inverse-power", "paper-1", 0, 12, "tiny", tuple(micro.items())))
    assert plain["stopped"] is False and plain["n_acquired"] == 12


def test_the_cli_runs_the_stopping_sampler_on_tiny_and_records_that_it_stopped(tmp_path, capsys):
    """``ctgym run --config tiny --policy inverse-power:stop=0.001`` (budget 40: on paper-1, seed 0,
    the loop's quality_ref levels off at about 32 images)."""
    from ctgym.cli import main

    out = tmp_path / "run"
    argv = ["run", "--config", "tiny", "--policy", "inverse-power:stop=0.001", "--budget", "40", "--out", str(out)]
    assert main([*argv, "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["policy"]["name"] == "inverse-power:stop=0.001" and report["policy"]["params"]["stop"] == 0.001
    assert report["totals"]["stopped"] is True and report["totals"]["acquired"] < 40
    assert "the policy stopped the scan" in capsys.readouterr().out
    assert main(["run", "--config", "tiny", "--policy", "inverse-power:stop=-1", "--out", str(tmp_path / "b")]) == 2
    assert "stop must be a finite number >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
