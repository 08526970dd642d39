"""The README's commands work: each ``ctgym`` command and the Python example run here, at the
MICRO tiny scale (see ``conftest.MICRO``), with their paths moved into a temporary folder; the
test command is ``.ci/run``'s; every file the README links to exists."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml

from ctgym.cli import main
from ctgym.config import config_dir

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEST_COMMAND = 'python -m pytest -q -m "not slow"'


def _blocks(language: str) -> list[str]:
    """The README's fenced code blocks of one language, in order."""
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


def readme_commands() -> list[str]:
    """Every ``ctgym`` command of the README's bash blocks, in order (``&&`` chains split)."""
    commands = []
    for block in _blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            commands += [part.strip() for part in line.split("&&") if part.strip().startswith("ctgym ")]
    return commands


@pytest.fixture
def micro_files(micro, tmp_path):
    """A folder for the outputs, and the MICRO tiny config as a file."""
    folder = tmp_path
    config = yaml.safe_load((config_dir() / "tiny.yaml").read_text())
    for dotted, value in micro.items():
        section, key = dotted.split(".")
        config[section][key] = value
    config_path = folder / "micro.yaml"
    config_path.write_text(yaml.safe_dump(config))
    return folder, config_path


def _training_yaml(readme_yaml: Path, config_path: Path, out: Path) -> Path:
    """The README's training YAML at the MICRO scale: its algorithm and network, a few steps."""
    spec = yaml.safe_load(readme_yaml.read_text())
    spec["env"] = {**spec["env"], "config": str(config_path), "overrides": {}}
    spec["env"].update(train_samples="paper-1", val_samples="random:val")
    spec["env"].pop("measurement_store", None)
    spec.update(total_timesteps=16, n_envs=1, vec_env="dummy")
    spec["hyperparameters"] = {**spec.get("hyperparameters", {}), "n_steps": 8, "batch_size": 8, "n_epochs": 1}
    spec["eval"], spec["checkpoint"] = {"freq": 8, "episodes": 1}, {"freq": 8}
    out.write_text(yaml.safe_dump(spec))
    return out


def micro_argv(command: str, folder: Path, config_path: Path) -> list[str]:
    """``command``'s arguments at the MICRO scale, its outputs under ``folder``."""
    args = shlex.split(command)[1:]
    argv = []
    for i, arg in enumerate(args):
        option = args[i - 1] if i else ""
        if option == "--config":
            path = ROOT / arg
            if args[0] == "train":
                arg = str(_training_yaml(path, config_path, folder / f"train-{path.name}"))
            else:
                arg = str(config_path)
        elif option in ("--samples", "--sample"):
            arg = re.sub(r"random:(\w+):\d+-\d+", r"random:\1:0", arg)
        elif option == "--budget":
            arg = "14"
        arg = re.sub(r"(^|:)((?:runs|data)/\S*)", lambda m: m.group(1) + str(folder / m.group(2)), arg)
        argv.append(arg)
    return argv


def test_the_readme_has_the_main_job_and_the_test_command():
    commands = readme_commands()
    assert any(c.startswith("ctgym run --config fast --policy inverse-power --sample paper-1") for c in commands)
    assert TEST_COMMAND in _blocks("bash")[1]
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == TEST_COMMAND, "the README's test command is the last line of .ci/run"


def test_every_readme_command_runs_at_the_micro_scale(micro_files, capsys):
    folder, config_path = micro_files
    commands = readme_commands()
    assert {shlex.split(c)[1] for c in commands} >= {"run", "benchmark", "train", "dataset"}
    for command in commands:
        argv = micro_argv(command, folder, config_path)
        if "--quiet" not in argv and argv[0] in ("run", "benchmark"):
            argv.append("--quiet")
        assert main(argv) == 0, f"{command!r} (run as {argv}) failed: {capsys.readouterr().err}"
        for i, arg in enumerate(argv[:-1]):
            if arg == "--out":
                assert any(Path(argv[i + 1]).iterdir()), f"{command!r} wrote nothing to --out"


def test_the_readme_python_example_runs(micro_files):
    _, config_path = micro_files
    (example,) = _blocks("python")
    example = example.replace('config="fast"', f"config={str(config_path)!r}")
    assert example != _blocks("python")[0]
    scope: dict = {}
    exec(compile(example, "README.md", "exec"), scope)
    assert scope["terminated"] or scope["truncated"]


def test_every_file_the_readme_links_to_exists():
    text = README.read_text()
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    assert targets
    missing = [t for t in targets if not t.startswith("http") and not (ROOT / t).exists()]
    assert not missing, f"the README links to missing files: {missing}"


def test_the_readme_stays_short():
    assert len(README.read_text().splitlines()) <= 210
