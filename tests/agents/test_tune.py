"""`ctgym tune`: the tune YAML's errors, the checks before Ray starts, the install message, a
two-trial sweep on a local Ray instance and its resume."""

import csv
import json
import math
import signal
import subprocess
import sys
import time

import pytest
import yaml
from ctgym.agents import load_train_config, train
from ctgym.agents.train import validation_env
from ctgym.agents.tune import STATUSES, _study_record, tune
from ctgym.agents.tune_config import load_tune_config, trial_config

from ctgym.benchmark import ray_available
from ctgym.cli import main
from ctgym.errors import ConfigError, CtGymError


def _strict(text: str):
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c}"))


@pytest.fixture
def micro_study(tmp_path, micro_train_config):
    """``configs/tune/tune_tiny.yaml`` on a MICRO base (16 steps, validations at 8 and 16), its
    scheduler scaled to it: ``make(**changes)`` writes it (keys replaced) and gives its path."""

    def make(**changes):
        base = tmp_path / "micro.yaml"
        base.write_text(yaml.safe_dump(micro_train_config()))
        study = yaml.safe_load(open("configs/tune/tune_tiny.yaml"))
        study.update(base=str(base), scheduler={"type": "asha", "grace_period": 8, "reduction_factor": 2, "max_t": 16})
        study.update(changes)
        path = tmp_path / "study.yaml"
        path.write_text(yaml.safe_dump(study))
        return path

    return make


@pytest.fixture
def no_ray_start(monkeypatch):
    """Fail the test if anything starts Ray."""
    from ctgym.benchmark import executors

    def refuse(*args, **kwargs):
        pytest.fail("Ray was started")

    monkeypatch.setattr(executors, "init_ray", refuse)


def test_builtin_tune_yamls_load():
    tiny = load_tune_config("configs/tune/tune_tiny.yaml")
    assert load_tune_config("tune_tiny") == tiny
    assert tiny.base == "tiny_smoke" and tiny.num_samples == 2 and tiny.scheduler.type == "asha"
    real = load_tune_config("tune_maskable_ppo")
    assert real.base_config().env.config == "fast"
    assert {"hyperparameters.learning_rate", "hyperparameters.ent_coef", "policy.channels"} <= set(real.space)
    assert any(k.startswith("env.overrides.env.") for k in real.space)  # the reward's weights


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"num_sample": 2}, "unknown key 'num_sample'; allowed: base, space"),
        ({"space": {}}, "space is empty"),
        ({"space": {"hyperparameters.learnig_rate": {"uniform": [0, 1]}}}, "allowed there: learning_rate, n_steps"),
        ({"space": {"polcy.channels": {"choice": [8]}}}, "unknown key 'polcy'"),
        ({"space": {"env.overrides.env.streak_weigth": {"uniform": [0, 1]}}}, "allowed there: reward, "),
        ({"space": {"policy": {"choice": [8]}}}, "is a section, not a value; name one of its keys: policy.channels"),
        ({"space": {"seed.x": {"choice": [1]}}}, "seed is a value, not a section"),
        ({"space": {"hyperparameters.ent_coef": {"uniform": [0.1, 0.1]}}}, "is not a range"),
        ({"space": {"hyperparameters.ent_coef": {"loguniform": [0, 0.1]}}}, "needs lo > 0"),
        ({"space": {"hyperparameters.ent_coef": {"uniform": [0, 1], "choice": [0]}}}, "exactly one of"),
        (
            {"space": {"hyperparameters.ent_coef": {"normal": [0, 1]}}},
            "unknown key 'space.hyperparameters.ent_coef.normal'",
        ),
        ({"space": {"policy.channels": {"uniform": [8, 64]}}}, "policy.channels is not a real number (int)"),
        ({"space": {"hyperparameters.learning_rate": {"uniform": [-1, 1]}}}, "= -1.0 is refused by the base"),
        ({"space": {"policy.head": {"choice": ["pooled", "dense"]}}}, "space.policy.head = 'dense' is refused"),
        ({"scheduler": {"type": "hyperband", "grace_period": 8}}, "scheduler.type = 'hyperband'"),
        (
            {"scheduler": {"type": "asha", "grace_period": 32}},
            "grace_period (32 env steps) exceeds scheduler.max_t (16",
        ),
        ({"scheduler": {"type": "asha", "grace_period": 8, "reduction_factor": 1}}, "scheduler.reduction_factor = 1"),
        ({"metric": "reward"}, "metric = 'reward'"),
        ({"base": "nope"}, "base 'nope': train config 'nope' is neither a built-in"),
    ],
)
def test_tune_yaml_errors_are_named(micro_study, change, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        load_tune_config(micro_study(**change))


def test_bad_input_is_refused_before_ray_starts(micro_study, tmp_path, no_ray_start, capsys):
    # a bad YAML, an --out that is a file, a folder that holds no study: one line, exit 2, nothing written
    bad = micro_study(space={"hyperparameters.lr": {"uniform": [0, 1]}})
    assert main(["tune", "--config", str(bad), "--out", str(tmp_path / "a")]) == 2
    assert "unknown key 'hyperparameters.lr'" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    good = micro_study()
    (tmp_path / "file").write_text("x")
    assert main(["tune", "--config", str(good), "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    assert main(["tune", "--config", str(good), "--out", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "holds no ctgym tune study" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["notes.txt"]


def test_a_ray_address_where_no_head_answers_is_refused_before_the_study_is_written(
    micro_study, closed_port, tmp_path, no_ray_start, capsys
):
    out = tmp_path / "a"
    argv = ["tune", "--config", str(micro_study()), "--out", str(out), "--ray-address", f"127.0.0.1:{closed_port}"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert f"--ray-address '127.0.0.1:{closed_port}': no Ray head answers there" in err and "HOST:PORT" in err
    assert len(err.splitlines()) == 1 and not out.exists()


def test_another_study_on_the_same_folder_is_refused(micro_study, tmp_path, no_ray_start):
    study = load_tune_config(micro_study())
    out = tmp_path / "study"
    out.mkdir()
    (out / "tune.yaml").write_text(yaml.safe_dump(_study_record(study, study.base_config())))
    other = micro_study(num_samples=3)
    with pytest.raises(ConfigError, match=r"holds a study of another tune YAML: it differs in num_samples \(2 -> 3\)"):
        tune(other, out)
    same = micro_study()
    base = study.base_config().model_dump(mode="json")
    base["total_timesteps"] = 32
    (tmp_path / "micro.yaml").write_text(yaml.safe_dump(base))  # the same tune YAML, its base changed
    with pytest.raises(ConfigError, match=r"base\.total_timesteps \(16 -> 32\)"):
        tune(same, out)
    assert sorted(p.name for p in out.iterdir()) == ["tune.yaml"]


def test_without_ray_tune_the_command_says_how_to_install(micro_study, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails
    monkeypatch.setitem(sys.modules, "ray.tune", None)
    assert main(["tune", "--config", str(micro_study()), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "pip install 'ctgym[ray]'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()
    with pytest.raises(CtGymError, match="Ray Tune"):
        tune(micro_study(), tmp_path / "s")


def test_a_reward_key_changes_the_training_reward_not_the_validation_one(micro_train_config):
    base = load_train_config(micro_train_config())
    cfg = trial_config(base, {"env.overrides.env.streak_weight": 1.5, "hyperparameters.learning_rate": 2e-3})
    assert cfg.env_config().env.streak_weight == 1.5 and cfg.params()["learning_rate"] == 2e-3
    assert cfg.eval.overrides == {"env.streak_weight": base.env_config().env.streak_weight}
    assert load_train_config(cfg.model_dump(mode="json")) == cfg  # what the trial's train.yaml holds
    env = validation_env(cfg)
    try:
        assert env.unwrapped.config.env.streak_weight == base.env_config().env.streak_weight
        assert env.unwrapped.config.recon.loop_shape == cfg.env_config().recon.loop_shape  # the rest: training's
    finally:
        env.close()


def test_on_validation_gets_each_validation(micro_train_config, tmp_path):
    calls = []
    train(micro_train_config(), tmp_path / "run", progress=False, on_validation=calls.append)
    summary = _strict((tmp_path / "run" / "summary.json").read_text())
    assert [c["timesteps"] for c in calls] == [8, 16]
    assert calls[-1]["validation_return"] == summary["last_val_mean_reward"]
    assert calls[-1]["best_validation_return"] == summary["best_val_mean_reward"]
    assert calls[-1]["best_validation_return"] == max(c["validation_return"] for c in calls)


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.ray  # about 80 s on 2 shared cores (Ray's start, two MICRO trials, a restore); 150 s under load
@pytest.mark.skipif(not ray_available(), reason="Ray is not installed (pip install 'ctgym[ray]')")
def test_two_trial_sweep_reads_back_and_resumes(micro_study, tmp_path, local_ray):
    path = micro_study()
    study = load_tune_config(path)
    out = tmp_path / "study"
    document = tune(path, out, verbose=0)
    rows = document["trials"]
    assert len(rows) == 2 and document == _strict((out / "results.json").read_text())
    with open(out / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [r["trial"] for r in table] == [r["trial"] for r in rows]
    space = study.space
    for row in rows:
        assert row["status"] in ("finished", "stopped") and row["status"] in STATUSES, row
        assert row["steps"] in (8, 16) and row["error"] is None
        assert math.isfinite(row["best_validation_return"]) and math.isfinite(row["last_validation_return"])
        for key, dist in space.items():  # tune_tiny's: loguniform, uniform, an env config key
            lo, hi = getattr(dist, dist.kind)
            assert lo <= row[key] <= hi, key
        folder = out / row["run_folder"]
        cfg = load_train_config(folder / "train.yaml")  # the trial's own config, its sampled values in it
        assert cfg.params()["learning_rate"] == row["hyperparameters.learning_rate"]
        assert cfg.params()["ent_coef"] == row["hyperparameters.ent_coef"]
        assert cfg.env_config().env.streak_weight == row["env.overrides.env.streak_weight"]
        assert cfg.eval.overrides == {"env.streak_weight": 0.0}  # validated on the base's reward
        assert (folder / "summary.json").is_file() == (row["status"] == "finished")
    assert rows[0]["hyperparameters.learning_rate"] != rows[1]["hyperparameters.learning_rate"]
    assert document["best_trial"] == max(rows, key=lambda r: r["best_validation_return"])["trial"]

    # the same study again: the Tuner is restored, no trial trains again
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}
    again = tune(path, out, verbose=0)
    assert again["trials"] == rows
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()} == stamps


@pytest.mark.ray
@pytest.mark.slow  # about 4 min on 2 loaded cores
@pytest.mark.skipif(not ray_available(), reason="Ray is not installed (pip install 'ctgym[ray]')")
def test_an_interrupted_study_continues_its_trials_from_their_checkpoints(micro_study, tmp_path, local_ray):
    path = micro_study()
    base = yaml.safe_load((tmp_path / "micro.yaml").read_text())
    base["total_timesteps"] = 24  # steps left after the first checkpoint, at 8, where the study is interrupted
    (tmp_path / "micro.yaml").write_text(yaml.safe_dump(base))
    path = tmp_path / "study.yaml"
    study = yaml.safe_load(path.read_text())
    study["scheduler"]["max_t"] = 24
    path.write_text(yaml.safe_dump(study))
    out = tmp_path / "study"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ctgym.cli", "tune", "--config", str(path), "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 400
        while not list(out.glob("runs/*/checkpoints/model_8_steps.zip")):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read() if proc.poll() else "timeout"
            time.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # Ray Tune saves the study's state and stops its trials
        output, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    first = _strict((out / "results.json").read_text())["trials"]
    assert "unfinished" in {r["status"] for r in first} and "rerun the same command" in output
    interrupted = {r["trial"] for r in first if r["status"] == "unfinished"}

    rows = tune(path, out, verbose=0)["trials"]
    assert [r["status"] for r in rows] == ["finished", "finished"] and [r["steps"] for r in rows] == [24, 24]
    for row in rows:
        summary = _strict((out / row["run_folder"] / "summary.json").read_text())
        if row["trial"] in interrupted and (out / row["run_folder"] / "checkpoints" / "model_8_steps.zip").is_file():
            assert summary["resumed_from"] is not None, row  # continued from its checkpoint, not trained again
