"""`ctgym train` stopped by SIGTERM or SIGINT: a checkpoint of the steps made, no finished-run
files, a validation under way dropped, workers gone, and a resume that continues from it."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ctgym.agents import train
from ctgym.agents.train import FixedSamples, TrainingStopped
from stable_baselines3.common.callbacks import BaseCallback

REPO = Path(__file__).resolve().parents[2]


class _SignalAt(BaseCallback):
    """Sends ``signum`` to this process at env step ``step`` (a user's Ctrl-C, a scheduler's SIGTERM)."""

    def __init__(self, step: int, signum: int):
        super().__init__()
        self.step, self.signum = step, signum

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            os.kill(os.getpid(), self.signum)
        return True


def _validation_steps(monkeypatch, signum=None) -> list:
    """Counts the validation env's steps; with ``signum``, its first step sends that signal."""
    calls = []
    step = FixedSamples.step

    def counted(self, action):
        calls.append(action)
        if signum is not None and len(calls) == 1:
            os.kill(os.getpid(), signum)
        return step(self, action)

    monkeypatch.setattr(FixedSamples, "step", counted)
    return calls


CASES = {
    # (the step at which a callback signals, or None: the validation's first step does; the signal)
    "SIGTERM in a rollout": (5, signal.SIGTERM),
    "SIGINT as a validation is due": (8, signal.SIGINT),
    "SIGTERM during a validation": (None, signal.SIGTERM),
}


@pytest.mark.parametrize(("at", "signum"), CASES.values(), ids=CASES.keys())
def test_a_signal_saves_a_checkpoint_that_resumes(at, signum, micro_train_config, tmp_path, monkeypatch):
    """The run stops at the next env step with a checkpoint of its steps and nothing of a finished
    run; resumed from that checkpoint it runs on to ``total_timesteps``."""
    out = tmp_path / "run"
    cfg = micro_train_config(checkpoint={"freq": 1000})  # 16 steps, a validation every 8
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    validation_steps = _validation_steps(monkeypatch, signum if at is None else None)
    callbacks = [] if at is None else [_SignalAt(at, signum)]
    with pytest.raises(TrainingStopped) as stopped:
        train(cfg, out, progress=False, callbacks=callbacks)

    steps = 8 if at is None else at
    exc = stopped.value
    assert (exc.signum, exc.steps, exc.exit_status) == (signum, steps, 128 + signum)
    assert exc.checkpoint == out / "checkpoints" / f"model_{steps}_steps.zip"
    assert f"--resume {exc.checkpoint}" in str(exc) and signal.Signals(signum).name in str(exc)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [exc.checkpoint.name]  # no .tmp left
    assert not (out / "model.zip").exists() and not (out / "summary.json").exists()  # the run is unfinished
    assert not (out / "eval" / "evaluations.npz").exists()  # no validation recorded, none half-recorded
    assert len(validation_steps) == (1 if at is None else 0)  # a due one did not start; one under way stopped
    assert {s: signal.getsignal(s) for s in handlers} == handlers

    monkeypatch.undo()
    model = train(cfg, out, resume=exc.checkpoint, progress=False)
    # the resumed run collects whole rollouts of 8 steps from the checkpoint's count up to 16 or past
    assert model.num_timesteps == steps + 8 * -(-(16 - steps) // 8)
    assert json.loads((out / "summary.json").read_text())["resumed_at_timesteps"] == steps
    timesteps = np.load(out / "eval" / "evaluations.npz")["timesteps"]
    assert list(timesteps) == list(range(steps + 8, model.num_timesteps + 1, 8))


def test_a_signal_after_the_last_step_finishes_the_run(micro_train_config, tmp_path):
    out = tmp_path / "run"
    cfg = micro_train_config(eval={"freq": 0})
    model = train(cfg, out, progress=False, callbacks=[_SignalAt(16, signal.SIGTERM)])
    assert model.num_timesteps == 16 and (out / "model.zip").exists() and (out / "summary.json").exists()


STOP_SCRIPT = """
import sys
from ctgym.cli import main
sys.exit(main(["train", "--config", sys.argv[1], "--out", sys.argv[2], "--quiet"]))
"""


def test_ctrl_c_to_a_run_with_subprocess_workers(micro_train_config, tmp_path, processes):
    """SIGINT to the whole process group, as Ctrl-C in a terminal sends it: the workers carry on
    with their step, the main process saves a checkpoint and exits 130, and no process is left."""
    import yaml

    cfg = micro_train_config(
        total_timesteps=100_000, n_envs=2, vec_env="subprocess", eval={"freq": 0}, checkpoint={"freq": 8}
    )
    config, out = tmp_path / "train.yaml", tmp_path / "run"
    config.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-c", STOP_SCRIPT, str(config), str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a shell gives a job
    )
    started = []
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoints" / "model_8_steps.zip").exists():
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no checkpoint in 300 s"
            time.sleep(0.1)
        started = processes.descendants(proc.pid)
        assert len(started) >= 2  # the two env workers
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        assert processes.wait_for_exit(started, 5) == []
    finally:
        for pid in [proc.pid, *started]:
            if processes.running(pid):
                os.kill(pid, signal.SIGKILL)
    last = err.strip().splitlines()[-1]
    assert last.startswith("ctgym: stopped by SIGINT at ") and "--resume" in last, last
    checkpoint = Path(last.rsplit("--resume ", 1)[1])
    assert checkpoint.exists() and checkpoint.parent == out / "checkpoints"
    assert int(checkpoint.name.split("_")[1]) >= 8
    assert not (out / "model.zip").exists()
