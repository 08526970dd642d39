"""``ctgym benchmark`` against what a long run meets: bad specs and paths refused before anything
is written, damaged files rerun or named, a replaced agent file refused, and no worker left
running after SIGTERM or SIGKILL of the benchmark."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import pytest

import ctgym.benchmark.executors as executors
import ctgym.benchmark.store as store
from ctgym.cli import main
from ctgym.errors import ConfigError
from ctgym.policies import parse_policy

REPO = Path(__file__).resolve().parents[2]
BASE = ["benchmark", "--config", "tiny", "--samples", "paper-1", "--budget", "12", "--workers", "1", "--quiet"]


def _tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _code(argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors
        return exc.code


class _Spaces(gym.Env):
    """Only an env's spaces, to build a model without simulating (never stepped)."""

    def __init__(self, npix: int):
        from ctgym.observation import observation_space

        self.observation_space = observation_space(npix)
        self.action_space = gym.spaces.Discrete(npix)


def _save_agent(path: Path, seed: int, npix: int = 48) -> Path:
    """A small untrained MaskablePPO for tiny's 48-pixel sphere (another seed: other weights)."""
    from ctgym.agents.config import load_train_config
    from ctgym.agents.train import build_model
    from stable_baselines3.common.vec_env import DummyVecEnv

    cfg = load_train_config(
        {
            "algorithm": "maskable_ppo",
            "seed": seed,
            "policy": {"channels": 4, "layers": 1, "net_arch": [8]},
            "hyperparameters": {"n_steps": 8, "batch_size": 8},
        }
    )
    build_model(cfg, DummyVecEnv([lambda: _Spaces(npix)]), None).save(path)
    return path


@pytest.fixture(scope="module")
def agents(tmp_path_factory) -> dict[str, Path]:
    """Two tiny agents, one of another config's sphere, a file that is no zip and a foreign SB3 model."""
    from stable_baselines3 import PPO

    folder = tmp_path_factory.mktemp("agents")
    (folder / "notzip.zip").write_text("not a zip")
    PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=8, batch_size=8).save(folder / "cartpole.zip")
    return {
        "a": _save_agent(folder / "a.zip", 0),
        "b": _save_agent(folder / "b.zip", 1),
        "fast": _save_agent(folder / "fast.zip", 0, npix=768),
        "notzip": folder / "notzip.zip",
        "cartpole": folder / "cartpole.zip",
    }


# (policies, extra arguments, words of the error)
REFUSED = {
    "r below 0": ("inverse-power:r=-5", [], ["'inverse-power:r=-5'", "r must be", "from 0 to 90", "-5"]),
    "s=0": ("inverse-power:s=0", [], ["s must be", "from 1 to 1000", "got 0"]),
    "r=nan": ("max-absorption:r=nan", [], ["r must be a finite number", "nan"]),
    "r=inf": ("inverse-power:r=inf", [], ["r must be a finite number", "inf"]),
    "nside=0": ("whole-sphere:nside=0", [], ["nside must be an integer from 1 to 256", "got 0"]),
    "nside=10^5": ("whole-sphere:nside=100000", [], ["nside must be an integer from 1 to 256", "100000"]),
    "n_views=0": ("circular:n_views=0", [], ["n_views must be an integer from 1", "got 0"]),
    "n_views=1.5": ("circular:n_views=1.5", [], ["n_views='1.5' is not an int"]),
    "tilt inf": ("circular:tilt_deg=inf", [], ["tilt_deg must be a finite number", "inf"]),
    "repeated key": ("inverse-power:r=5:r=6", [], ["r is given twice"]),
    "same spec twice": ("inverse-power:r=20:s=10,inverse-power:s=10:r=20", [], ["named twice"]),
    "not a zip": ("ppo:{notzip}", [], ["notzip.zip", "not a model saved by ctgym train"]),
    "foreign model": (
        "ppo:{cartpole}",
        [],
        ["cartpole.zip", "does not fit the env", "Discrete(2)", "not ctgym's Dict observation"],
    ),
    "other config's model": ("ppo:{fast}", [], ["fast.zip", "does not fit the env", "768", "48"]),
    "bad sweep": ("random", ["--sweep", "r=5,-5", "s=10"], ["--sweep", "r must be", "from 0 to 90", "-5"]),
    "sweep s=0": ("random", ["--sweep", "r=5", "s=0,10"], ["--sweep", "s must be", "got 0"]),
    "empty samples": ("random", ["--samples", ""], ["no samples given", "paper-1"]),
    "empty samples list": ("random", ["--samples", ","], ["no samples given"]),
    "negative member": ("random", ["--samples", "random:test:-3"], ["'-3'", "non-negative", "0-99", "100 samples"]),
    "empty metrics": ("random", ["--metrics", ""], ["no metrics given", "quality_ref"]),
    "a Ray address, no Ray executor": (
        "random",
        ["--ray-address", "10.0.0.5:6379"],
        ["--ray-address '10.0.0.5:6379' is for --executor ray", "'local'"],
    ),
    "a Ray address without a port": (
        "random",
        ["--executor", "ray", "--ray-address", "head-node"],
        ["--ray-address 'head-node' is not an address", "HOST:PORT", "ray://HOST:PORT"],
    ),
}


@pytest.mark.parametrize("policies, extra, words", REFUSED.values(), ids=REFUSED.keys())
def test_bad_arguments_are_refused_before_anything_is_written(policies, extra, words, agents, tmp_path, capsys):
    """Each bad spec, sweep or sample list: one line, exit 2, no folder; the folder is then free
    for a good run (nothing locks it)."""
    out = tmp_path / "b03"
    policies = policies.format(**{k: str(p) for k, p in agents.items()})
    assert _code([*BASE, "--policies", policies, *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("ctgym: error: ")
    for w in words:
        assert w in err, (w, err)
    assert "Traceback" not in err and not out.exists()


def test_a_ray_address_where_no_head_answers_is_refused_at_once(closed_port, tmp_path, capsys):
    """``ray.init`` would retry for minutes; the benchmark names the address within seconds."""
    out = tmp_path / "b"
    t0 = time.monotonic()
    argv = [*BASE, "--policies", "random", "--executor", "ray", "--ray-address", f"127.0.0.1:{closed_port}"]
    assert _code([*argv, "--out", str(out)]) == 2
    assert time.monotonic() - t0 < 30
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"--ray-address '127.0.0.1:{closed_port}': no Ray head answers there" in err, err
    assert "ray start --head" in err and not out.exists()


def test_specs_have_one_canonical_form():
    a, b = parse_policy("inverse-power:r=20:s=10"), parse_policy("inverse-power:s=10:r=20.0")
    assert a == b and a.text == b.text == "inverse-power:r=20:s=10"
    assert parse_policy("circular:tilt_deg=7.25:n_views=08").text == "circular:n_views=8:tilt_deg=7.25"
    assert parse_policy("inverse-power:r=7.123456789").text == "inverse-power:r=7.123456789"  # no rounding
    assert parse_policy(" whole-sphere:nside=2 ").text == "whole-sphere:nside=2"
    for text in ("inverse-power:r=5:s=7:r=5", "circular:n_views=2:n_views=2"):
        with pytest.raises(ConfigError, match="given twice"):
            parse_policy(text)


def test_the_range_of_a_parameter_is_declared_once():
    """The constructor refuses what the spec refuses, with the same words."""
    from ctgym.baselines import Circular, WholeSphere

    for cls, spec, kwargs in [
        (WholeSphere, "whole-sphere:nside=0", {"nside": 0}),
        (Circular, "circular:n_views=0", {"n_views": 0}),
        (Circular, "circular:tilt_deg=nan", {"tilt_deg": float("nan")}),
    ]:
        with pytest.raises(ConfigError) as from_spec:
            parse_policy(spec)
        with pytest.raises(ConfigError) as from_constructor:
            cls(**kwargs)
        assert str(from_constructor.value).split(", got")[0] in str(from_spec.value)


def test_a_run_that_failed_before_its_first_episode_does_not_lock_its_folder(tmp_path, monkeypatch, capsys):
    """An error once the run started leaves a manifest but no finished episode: a later run with
    other arguments takes the folder over."""
    out = tmp_path / "b03"

    def boom(task):
        raise RuntimeError("episode crashed")

    monkeypatch.setattr(executors, "run_task", boom)
    with pytest.raises(RuntimeError, match="episode crashed"):
        main([*BASE, "--policies", "greedy", "--out", str(out)])
    assert (out / "benchmark.json").is_file() and not list(out.glob("episodes/*.json"))
    monkeypatch.undo()
    assert main([*BASE, "--policies", "random", "--out", str(out)]) == 0
    assert json.loads((out / "benchmark.json").read_text())["policies"] == ["random"]
    assert "1 run, 0 already finished" in capsys.readouterr().out


# --out given as: (folder in tmp_path or an absolute path, words of the error)
OUT_PATHS = {
    "a regular file": ("file.txt", ["'", "file.txt", "exists and is not a folder"]),
    "under a file": ("file.txt/b", ["file.txt", "which is a file, not a folder"]),
    "under /proc": ("/proc/ctgym-benchmark", ["/proc", "cannot create folders"]),
    "under /sys": ("/sys/ctgym-benchmark", ["/sys", "cannot create folders"]),
    "empty": ("", ["--out is empty"]),
    "read-only folder": ("ro/b", ["ro", "cannot create folders", "Permission denied"]),
    "a foreign folder": ("mine", ["mine", "not a benchmark folder"]),
}


@pytest.mark.parametrize("out, words", OUT_PATHS.values(), ids=OUT_PATHS.keys())
def test_an_unusable_out_is_refused_before_any_work(out, words, tmp_path, capsys, monkeypatch):
    if out.startswith("ro") and os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    (tmp_path / "file.txt").write_text("keep me")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    (tmp_path / "ro").mkdir(mode=0o555)
    before = _tree(tmp_path)
    monkeypatch.setattr(executors, "run_task", lambda task: pytest.fail("an episode ran"))
    target = out if out.startswith("/") or not out else str(tmp_path / out)
    try:
        assert _code([*BASE, "--policies", "random", "--out", target]) == 2
    finally:
        (tmp_path / "ro").chmod(0o755)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    for w in words:
        assert w in err, (w, err)
    assert _tree(tmp_path) == before and (tmp_path / "file.txt").read_text() == "keep me"


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished two-seed benchmark of one policy, copied by the tests that damage it."""
    out = tmp_path_factory.mktemp("finished") / "b"
    assert main([*BASE, "--policies", "random", "--seeds", "2", "--out", str(out)]) == 0
    return out


DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "empty": lambda p: p.write_bytes(b""),
    "garbage": lambda p: p.write_bytes(b"garbage " * 100),
    "a list": lambda p: p.write_text("[1, 2]"),
}


@pytest.mark.parametrize(
    "damaged, how",
    [(f, h) for f in ("record", "volume") for h in ("truncated", "empty", "garbage")]
    + [("manifest", h) for h in ("truncated", "a list")],
)
def test_a_damaged_file_is_rerun_or_named(damaged, how, finished, tmp_path, capsys):
    """A damaged episode (record or reconstruction of seed 0) is run again, and said so; a
    damaged manifest is an error naming the file and what to do."""
    out = tmp_path / "b"
    shutil.copytree(finished, out)
    record = next(out.glob("episodes/random--paper-1--seed0--*.json"))
    volume = record.with_suffix(".npy")
    target = {"record": record, "volume": volume, "manifest": out / "benchmark.json"}[damaged]
    DAMAGE[how](target)
    rerun = damaged != "manifest"
    code = main([*BASE, "--policies", "random", "--seeds", "2", "--out", str(out)])
    captured = capsys.readouterr()
    if rerun:
        assert code == 0, captured.err
        assert f"{target.name} is damaged" in captured.err
        assert "1 run, 1 already finished" in captured.out
        store._check_npy(volume)  # whole again
        assert json.loads(record.read_text())["seed"] == 0
        assert main([*BASE, "--policies", "random", "--seeds", "2", "--out", str(out)]) == 0
        assert "0 run, 2 already finished" in capsys.readouterr().out
    else:
        assert code == 2
        err = captured.err.strip().splitlines()[-1]
        assert "benchmark.json" in err and "damaged" in err and "2 finished episode(s)" in err
        assert "restore it" in err and "delete" in err and "Traceback" not in captured.err


def test_a_replaced_agent_file_is_refused_on_resume(agents, tmp_path, monkeypatch, capsys):
    """Interrupt a two-seed benchmark of ppo:agent.zip after its first episode, copy another model
    over agent.zip: the resume names the file and runs nothing; the manifest and each record hold
    the model's hash and steps."""
    from ctgym.agents import load

    agent = tmp_path / "agent.zip"
    shutil.copy(agents["a"], agent)
    out = tmp_path / "b"
    args = [*BASE, "--policies", f"ppo:{agent}", "--seeds", "2", "--out", str(out)]
    real, writes = store.write_atomic, []

    def interrupt_second_episode(path, data):
        if Path(path).parent.name == "episodes":
            writes.append(path)
            if len(writes) == 3:
                raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr(store, "write_atomic", interrupt_second_episode)
    assert main(args) == 130
    monkeypatch.setattr(store, "write_atomic", real)
    identity = {"sha256": load(agent).sha256, "num_timesteps": 0}
    assert json.loads((out / "benchmark.json").read_text())["agents"] == {f"ppo:{agent}": identity}
    (record,) = out.glob("episodes/*.json")
    played = json.loads(record.read_text())["played"]["params"]
    assert {k: played[k] for k in identity} == identity
    shutil.copy(agents["b"], agent)
    monkeypatch.setattr(executors, "run_task", lambda task: pytest.fail("an episode ran"))
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"agent file {str(agent)!r} has changed" in err and identity["sha256"][:12] in err
    assert "put the first file back" in err
    assert len(list(out.glob("episodes/*.json"))) == 1


# The local executor on two workers whose "episodes" sleep (the first 0.1 s, the others 10 min):
# stopped once the first has come back, as the benchmark is stopped after its first episode.
POOL_SCRIPT = """
import functools, select, sys
import ctgym.benchmark.executors as ex
from ctgym.process import sigterm_as_exit
ex.run_task = functools.partial(select.select, [], [], [])  # sleeps its argument, s; picklable
with sigterm_as_exit():
    for item in ex.execute([0.1, 600.0, 600.0], workers=2):
        print("first", flush=True)
"""


def _start(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _kill(proc: subprocess.Popen, started: list[int], processes) -> None:
    """After a test: kill what it started and still runs (a failed test leaves no process)."""
    for pid in [proc.pid, *started]:
        if processes.running(pid):
            os.kill(pid, signal.SIGKILL)
    proc.communicate(timeout=30)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_no_pool_worker_outlives_its_parent(signum, processes):
    """Workers busy with an episode end within seconds of SIGTERM (the parent stops them) or
    SIGKILL (they notice the parent is gone), and multiprocessing's resource tracker with them."""
    proc, started = _start([sys.executable, "-c", POOL_SCRIPT]), []
    try:
        assert proc.stdout.readline().strip() == "first", proc.stderr.read()
        started = processes.descendants(proc.pid)
        assert len(started) >= 2  # the workers (and the resource tracker)
        proc.send_signal(signum)
        assert proc.wait(timeout=30) == (143 if signum == signal.SIGTERM else -signal.SIGKILL)
        assert processes.wait_for_exit(started, 5) == []
    finally:
        _kill(proc, started, processes)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_no_worker_outlives_a_stopped_benchmark(signum, tmp_path, processes):
    """A two-worker benchmark stopped after its first episode: every process it started (the
    workers, multiprocessing's resource tracker) is gone within seconds, and the finished
    episode is kept (a minute or two: the workers build their environments)."""
    out = tmp_path / "rt"
    argv = [sys.executable, "-m", "ctgym.cli", *BASE[:-3], "--workers", "2", "--quiet", "--out", str(out)]
    proc, started = _start([*argv, "--policies", "random,greedy", "--seeds", "2"]), []
    try:
        deadline = time.monotonic() + 300
        while not list(out.glob("episodes/*.json")):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no episode finished in 300 s"
            time.sleep(0.2)
        started = processes.descendants(proc.pid)
        assert len(started) >= 2
        proc.send_signal(signum)
        assert proc.wait(timeout=30) == (143 if signum == signal.SIGTERM else -signal.SIGKILL)
        assert processes.wait_for_exit(started, 5) == []
    finally:
        _kill(proc, started, processes)
    assert list(out.glob("episodes/*.json"))
