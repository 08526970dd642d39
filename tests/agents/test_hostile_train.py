"""Hostile `ctgym train` and `ppo:` agents: refused before any work, one named error, nothing
left behind; a resume applies what may change and refuses the rest."""

import hashlib
import importlib
import json
import os
import shutil
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import yaml
from ctgym.agents import load, train
from ctgym.agents.train import RESUMABLE

from ctgym.acquisition import AcquisitionSession
from ctgym.cli import main
from ctgym.config import load_config
from ctgym.errors import ConfigError
from ctgym.policies import build_policy, describe_policy, parse_policy


def _snapshot(folder) -> dict[str, str]:
    """Every file under ``folder`` with the hash of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def no_training(monkeypatch):
    """Building a training env or scanning a sample fails the test: the refusal came too late."""

    def fail(*args, **kwargs):
        pytest.fail("work started before the input was refused")

    # the module, not the function ctgym.agents.train that shadows its name in the package
    monkeypatch.setattr(importlib.import_module("ctgym.agents.train"), "make_vec_env", fail)
    monkeypatch.setattr(AcquisitionSession, "scout", fail)


OUT_CASES = {
    "a regular file": (lambda t: ["--out", str(t / "file.txt")], ["file.txt", "exists and is not a folder"]),
    "--force onto a regular file": (
        lambda t: ["--force", "--out", str(t / "file.txt")],
        ["file.txt", "exists and is not a folder"],
    ),
    "under a regular file": (lambda t: ["--out", str(t / "file.txt" / "run")], ["file.txt", "is a file"]),
    "under /proc": (lambda t: ["--out", "/proc/ctgym-train"], ["/proc", "cannot create folders"]),
    "under /sys": (lambda t: ["--out", "/sys/ctgym-train"], ["/sys", "cannot create folders"]),
    "empty": (lambda t: ["--out", ""], ["--out", "empty"]),
    "a foreign folder with --force": (lambda t: ["--force", "--out", str(t / "mine")], ["not a ctgym train folder"]),
}


@pytest.mark.parametrize(("argv", "words"), OUT_CASES.values(), ids=OUT_CASES.keys())
def test_an_unusable_out_is_refused_before_training(argv, words, micro_train_config, tmp_path, capsys, no_training):
    (tmp_path / "file.txt").write_text("keep me")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(micro_train_config()))
    before = _snapshot(tmp_path)
    assert main(["train", "--config", str(config), "--quiet", *argv(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ctgym: error:"), err
    for w in words:
        assert w in err[0]
    assert _snapshot(tmp_path) == before and sorted(p.name for p in tmp_path.iterdir()) == [
        "file.txt",
        "mine",
        "train.yaml",
    ]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_an_out_under_a_read_only_folder_is_refused(micro_train_config, tmp_path, capsys, no_training):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match="cannot create folders"):
            train(micro_train_config(), ro / "run", progress=False)
        assert not (ro / "run").exists()
    finally:
        ro.chmod(0o755)


START_CASES = {
    "device banana": ({"device": "banana"}, ["device = 'banana'", "not a torch device", "cpu, cuda"]),
    "device cuda:99": ({"device": "cuda:99"}, ["device = 'cuda:99'"]),
    "store a regular file": (
        {"env": {"measurement_store": "{tmp}/file.txt"}},
        ["measurement data set", "file.txt", "not a folder"],
    ),
    "store under a file": (
        {"env": {"measurement_store": "{tmp}/file.txt/ds"}},
        ["measurement data set", "is a file"],
    ),
    "store under /proc": ({"env": {"measurement_store": "/proc/ctgym-ds"}}, ["measurement data set", "/proc"]),
}


@pytest.mark.parametrize(("change", "words"), START_CASES.values(), ids=START_CASES.keys())
def test_a_run_that_cannot_start_writes_no_output(change, words, micro_train_config, tmp_path, no_training):
    (tmp_path / "file.txt").write_text("keep me")
    change = json.loads(json.dumps(change).replace("{tmp}", str(tmp_path)))
    with pytest.raises(ConfigError) as refused:
        train(micro_train_config(**change), tmp_path / "run", progress=False)
    for w in words:
        assert w in str(refused.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]  # no run/, no train.yaml


def _forge(path, *, data=None, drop=(), replace=None) -> None:
    """Write an SB3-like zip at ``path``: the entries of ``data`` (a real model's zip) minus ``drop``,
    with ``replace`` ({name: bytes}) put in."""
    entries = {}
    if data is not None:
        with zipfile.ZipFile(data) as zf:
            entries = {n: zf.read(n) for n in zf.namelist() if n not in drop}
    entries.update(replace or {})
    with zipfile.ZipFile(path, "w") as zf:
        for name, blob in entries.items():
            zf.writestr(name, blob)


def _with_data(model_zip, **changes) -> bytes:
    with zipfile.ZipFile(model_zip) as zf:
        data = json.loads(zf.read("data"))
    data.update(changes)
    return json.dumps(data).encode()


RESUME_REFUSALS = {
    "distance_obs added": (
        {"env": {"overrides": {"env.distance_obs": True}}},
        "model.zip",
        ["checkpoint", "trained on env config 'tiny'", "'distance'", "env.distance_obs: true"],
    ),
    "channels and learning rate changed": (
        {"policy": {"channels": 16}, "hyperparameters": {"learning_rate": 1e-2}},
        "model.zip",
        ["policy.channels (8 -> 16)", "only " + ", ".join(RESUMABLE)],
    ),
    "training pool changed": (
        {"env": {"train_samples": "random:train:0-3"}},
        "checkpoints/model_8_steps.zip",
        ["env.train_samples ('paper-1' -> 'random:train:0-3')", "train.yaml"],
    ),
    "validation episodes changed": ({"eval": {"freq": 8, "episodes": 2}}, "model.zip", ["eval.episodes (1 -> 2)"]),
    "another algorithm": ({"algorithm": "ppo"}, "model.zip", ["is a maskable_ppo model; the config trains ppo"]),
    "no such checkpoint": ({}, "checkpoints/model_99_steps.zip", ["does not exist"]),
    "a forged checkpoint": ({}, "forged.zip", ["forged.zip", "no readable observation and action spaces"]),
    "unreadable validations": ({"total_timesteps": 24}, "model.zip", ["evaluations.npz", "do not read"]),
}


@pytest.mark.parametrize(("change", "checkpoint", "words"), RESUME_REFUSALS.values(), ids=RESUME_REFUSALS.keys())
def test_a_refused_resume_leaves_the_run_as_it_was(
    change, checkpoint, words, micro_run, micro_train_config, tmp_path, no_training
):
    run = tmp_path / "run"
    shutil.copytree(micro_run, run)
    _forge(
        run / "forged.zip",
        replace={"data": b'{"policy_class": {"__module__": "sb3_contrib.common.maskable.policies"}}'},
    )
    if "do not read" in words:
        (run / "eval" / "evaluations.npz").write_bytes(b"PK\x03\x04 torn")
    before = _snapshot(run)
    with pytest.raises(ConfigError) as refused:
        train(micro_train_config(**change), run, resume=run / checkpoint, progress=False)
    for w in words:
        assert w in str(refused.value), str(refused.value)
    assert _snapshot(run) == before


def test_a_checkpoint_outside_any_run_is_not_resumed(micro_run, micro_train_config, tmp_path, no_training):
    loose = tmp_path / "loose.zip"
    shutil.copy(micro_run / "model.zip", loose)
    with pytest.raises(ConfigError, match="lies in no ctgym train folder"):
        train(micro_train_config(total_timesteps=24), tmp_path / "new", resume=loose, progress=False)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    ("change", "timesteps"),
    [
        ({}, [8, 16]),  # a finished run resumed as it is: nothing to learn, its validations kept
        ({"total_timesteps": 24, "hyperparameters": {"learning_rate": 1e-2}}, [8, 16, 24]),
    ],
    ids=["unchanged", "more steps, another learning rate"],
)
def test_resume_applies_the_resumable_keys_and_keeps_the_best(
    change, timesteps, micro_run, micro_train_config, tmp_path
):
    run = tmp_path / "run"
    shutil.copytree(micro_run, run)
    old = json.loads((run / "summary.json").read_text())
    assert old["best_val_mean_reward"] is not None
    cfg = micro_train_config(**change)
    model = train(cfg, run, resume=run / "model.zip", progress=False)

    lr = cfg["hyperparameters"].get("learning_rate", 3e-4)
    assert model.learning_rate == lr and model.lr_schedule(1.0) == lr
    assert model.num_timesteps == cfg["total_timesteps"]
    written = yaml.safe_load((run / "train.yaml").read_text())
    assert written["total_timesteps"] == cfg["total_timesteps"]
    assert written["hyperparameters"].get("learning_rate", 3e-4) == lr
    assert load(run).model.learning_rate == lr  # the saved model carries it too

    evals = np.load(run / "eval" / "evaluations.npz")
    assert list(evals["timesteps"]) == timesteps
    summary = json.loads((run / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))
    means = evals["results"].mean(axis=1)
    assert summary["best_val_mean_reward"] == pytest.approx(means.max())
    assert summary["best_val_mean_reward"] >= old["best_val_mean_reward"]
    assert summary["last_val_mean_reward"] == pytest.approx(means[-1])


def _cartpole(path) -> None:
    from stable_baselines3 import PPO

    PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=16, batch_size=16).save(path)


AGENT_CASES = {
    "trained on tiny, run on fast": (
        lambda run, t: run,
        ["trained on env config 'tiny'", "48 pixels (loop_nside 2)", "768 pixels (loop_nside 8)", "config 'fast'"],
    ),
    "an SB3 CartPole model": (
        lambda run, t: (_cartpole(t / "cartpole.zip"), t / "cartpole.zip")[1],
        ["cartpole.zip", "Discrete(2)", "not ctgym's Dict observation"],
    ),
}


@pytest.mark.parametrize(("agent", "words"), AGENT_CASES.values(), ids=AGENT_CASES.keys())
def test_an_agent_of_other_spaces_is_refused_before_the_scout_scan(
    agent, words, micro_run, tmp_path, capsys, no_training
):
    path = agent(micro_run, tmp_path)
    out = tmp_path / "episode"
    assert main(["run", "--config", "fast", "--policy", f"ppo:{path}", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ctgym: error:"), err
    for w in words:
        assert w in err[0], err[0]
    assert not out.exists()


def test_ppo_accepts_a_run_folder(micro_run, micro):
    spec = parse_policy(f"ppo:{micro_run}")
    agent = build_policy(spec, config=load_config("tiny", {**micro, **spec.overrides()}), seed=0)
    assert agent.path == str(micro_run / "model.zip")
    assert describe_policy(agent, spec)["params"]["path"] == str(micro_run)
    with pytest.raises(ConfigError, match=r"run folder holding model\.zip"):
        parse_policy(f"ppo:{micro_run / 'eval'}")  # a folder without model.zip


LOAD_CASES = {
    "empty path": (lambda run, t: "", ["empty"]),
    "blank path": (lambda run, t: "  ", ["empty"]),
    "not a zip": (lambda run, t: (t / "x.zip").write_bytes(b"hello") and t / "x.zip", ["not a model saved by"]),
    "no data entry": (lambda run, t: _forge(t / "x.zip", replace={"other": b"{}"}) or t / "x.zip", ["'data'"]),
    "data not a mapping": (
        lambda run, t: _forge(t / "x.zip", replace={"data": b"[1, 2]"}) or t / "x.zip",
        ["no mapping"],
    ),
    "no spaces (SB3's KeyError)": (
        lambda run, t: _forge(t / "x.zip", data=run / "model.zip", replace={"data": _forged_data(run)}) or t / "x.zip",
        ["no readable observation and action spaces"],
    ),
    "garbage spaces": (
        lambda run, t: (
            _forge(
                t / "x.zip",
                data=run / "model.zip",
                replace={"data": _with_data(run / "model.zip", observation_space={":serialized:": "aGVsbG8="})},
            )
            or t / "x.zip"
        ),
        ["saved spaces do not load"],
    ),
    "no weights": (
        lambda run, t: _forge(t / "x.zip", data=run / "model.zip", drop=("policy.pth",)) or t / "x.zip",
        ["does not load as a MaskablePPO"],
    ),
    "an SB3 CartPole model": (
        lambda run, t: (_cartpole(t / "cartpole.zip"), t / "cartpole.zip")[1],
        ["not an agent of ctgym/RoboticCT-v0"],
    ),
}


def _forged_data(run) -> bytes:
    with zipfile.ZipFile(run / "model.zip") as zf:
        data = json.loads(zf.read("data"))
    return json.dumps({k: v for k, v in data.items() if k not in ("observation_space", "action_space")}).encode()


@pytest.mark.parametrize(("make", "words"), LOAD_CASES.values(), ids=LOAD_CASES.keys())
def test_a_forged_or_foreign_agent_file_is_a_named_error(make, words, micro_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copy(micro_run / "model.zip", tmp_path / "model.zip")  # what load('') used to find in ./
    path = make(micro_run, tmp_path)
    with pytest.raises(ConfigError) as refused:
        load(path)
    for w in words:
        assert w in str(refused.value), str(refused.value)
