"""`ctgym train`: the training YAML's errors, the output folder, save / load / predict, resume."""

import json
from pathlib import Path

import numpy as np
import pytest
from ctgym.agents import load, load_train_config, train

from ctgym.cli import main
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.errors import ConfigError
from ctgym.robot.table import ROBOT_FOLDER


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"algorithm": "a2c"}, "algorithm = 'a2c'"),
        ({"total_timesteps": "many"}, "total_timesteps = 'many'"),
        ({"n_envs": 0}, "n_envs = 0"),
        ({"learning_rate": 1e-3}, "unknown key 'learning_rate'"),
        (
            {"hyperparameters": {"learning_rat": 1e-3}},
            "unknown key 'hyperparameters.learning_rat'; allowed: learning_rate",
        ),
        ({"hyperparameters": {"n_steps": "x"}}, "hyperparameters.n_steps = 'x'"),
        ({"algorithm": "dqn", "hyperparameters": {"n_epochs": 3}}, "unknown key 'hyperparameters.n_epochs'"),
        ({"eval": {"frq": 1}}, "unknown key 'eval.frq'; allowed: freq, episodes"),
        ({"eval": {"overrides": {"sphere.s": 1.0}}}, "eval.overrides sets 'sphere.s'; it may set only the reward's"),
        ({"eval": {"overrides": {"env.streak_weight": -1}}}, "eval.overrides {'env.streak_weight': -1}"),
        ({"env": {"config": "nope"}}, "env.config 'nope'"),
        ({"env": {"overrides": {"sphere.s": "x"}}}, "sphere.s = 'x'"),
        ({"env": {"train_samples": "random:bad"}}, "env.train_samples = 'random:bad'"),
        ({"env": {"val_samples": "paper-1"}}, "overlaps env.train_samples"),
        ({"env": {"train_samples": "random:val:0-3", "val_samples": "random:val"}}, "overlaps"),
        ({"algorithm": "ppo", "env": {"overrides": {"env.invalid_action": "raise"}}}, "invalid-action penalty"),
        ({"policy": {"head": "dense"}}, "policy.head = 'dense'"),
    ],
)
def test_training_yaml_errors_are_named(micro_train_config, change, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        load_train_config(micro_train_config(**change))


def test_builtin_training_yamls_load(tmp_path):
    names = sorted(p.stem for p in Path("configs/train").glob("*.yaml"))
    assert {"maskable_ppo", "maskable_ppo_2core", "ppo", "dqn", "tiny_smoke"} <= set(names)
    for name in names:  # every shipped training YAML loads, by path and by name
        cfg = load_train_config(f"configs/train/{name}.yaml")
        assert load_train_config(name) == cfg
    assert load_train_config("ppo").algorithm == "ppo" and load_train_config("dqn").algorithm == "dqn"
    bad = tmp_path / "bad.yaml"
    bad.write_text("algorithm: maskable_ppo\nn_env: 2\n")
    with pytest.raises(ConfigError, match="unknown key 'n_env'"):
        load_train_config(bad)
    # the CLI: one line, exit 2, nothing written
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "head",
    ["pooled", pytest.param("pixel", marks=pytest.mark.slow)],  # the pixel head: also tests/agents/test_pixel_head.py
)
def test_train_save_load_predict_and_resume(head, micro_train_config, micro, tmp_path):
    out = tmp_path / "run"
    cfg = micro_train_config(policy={"head": head})
    model = train(cfg, out, progress=False)
    assert model.num_timesteps == 16
    for rel in (
        "train.yaml",
        "model.zip",
        "best/best_model.zip",
        "checkpoints/model_8_steps.zip",
        "eval/evaluations.npz",
    ):
        assert (out / rel).is_file(), rel
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert summary["num_timesteps"] == 16 and summary["algorithm"] == "maskable_ppo"
    evals = np.load(out / "eval" / "evaluations.npz")
    assert list(evals["timesteps"]) == [8, 16] and evals["results"].shape == (2, 1)
    assert load_train_config(out / "train.yaml") == load_train_config(cfg)

    # load gives the same deterministic choices as the trained model, always valid
    agent = load(out)
    assert agent.description == {"algorithm": "MaskablePPO", "path": str(out / "model.zip"), "num_timesteps": 16}
    env = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro, invalid_action="raise")
    obs, _ = env.reset(seed=3)
    done = False
    while not done:
        action, _ = agent.predict(obs, deterministic=True)
        mask = env.action_masks()
        expected, _ = model.predict(obs, deterministic=True, action_masks=mask)
        assert isinstance(action, int) and mask[action] and action == int(expected)
        obs, _, term, trunc, _ = env.step(action)
        done = term or trunc

    # an existing folder is refused without --force; a wrong checkpoint is refused
    with pytest.raises(ConfigError, match="exists; pass --force"):
        train(cfg, out, progress=False)
    with pytest.raises(ConfigError, match="is a maskable_ppo model; the config trains ppo"):
        train({**cfg, "algorithm": "ppo"}, out, resume=out / "checkpoints" / "model_8_steps.zip", progress=False)

    # resume continues the step count from the checkpoint up to total_timesteps
    resumed = train(
        {**cfg, "total_timesteps": 24, "eval": {"freq": 0, "episodes": 1}},
        out,
        resume=out / "checkpoints" / "model_8_steps.zip",
        progress=False,
    )
    assert resumed.num_timesteps == 24
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_at_timesteps"] == 8 and summary["num_timesteps"] == 24
    assert (out / "checkpoints" / "model_24_steps.zip").is_file()


def test_training_and_validation_envs_read_the_measurement_store(micro_train_config, tmp_path):
    """Both the training envs and the validation env serve and fill ``env.measurement_store``:
    after a run the store holds the training sample and the validation sample."""
    store = tmp_path / "store"
    cfg = micro_train_config(env={"measurement_store": str(store)}, checkpoint={"freq": 0})
    train(cfg, tmp_path / "run", progress=False)
    (config_folder,) = [p for p in store.iterdir() if p.is_dir()]
    samples = sorted(p.name for p in config_folder.iterdir() if p.is_dir() and p.name != ROBOT_FOLDER)
    assert len(samples) == 2, samples  # paper-1 (training) and random:val member 0 (validation)
    assert (config_folder / ROBOT_FOLDER).is_dir()  # and the arm's pose table, built before the workers


def test_training_with_the_stop_action_trains_an_agent_that_plays_in_such_an_env(micro_train_config, micro, tmp_path):
    """``env.overrides: {env.stop_action: true}``: training runs (the pixel head, its stop logit
    included; no validation, to keep it short), the agent acts in npix + 1 actions, and
    ``ppo:PATH`` plays it in an env with the stop action, every choice valid."""
    from ctgym.policies import build_policy, parse_policy

    out = tmp_path / "run"
    cfg = micro_train_config(
        env={"overrides": {**micro, "env.stop_action": True}}, policy={"head": "pixel"}, eval={"freq": 0}
    )
    model = train(cfg, out, progress=False)
    assert model.num_timesteps == 16 and model.action_space.n == 49
    spec = parse_policy(f"ppo:{out}")
    assert spec.overrides()["env.stop_action"] is True
    env = RoboticCTEnv(config="tiny", sample="paper-1", overrides={**micro, **spec.overrides()}, invalid_action="raise")
    agent = build_policy(spec, config=env.config, seed=0)  # the space check passes
    obs, _ = env.reset(seed=3)
    done = False
    while not done:
        action, _ = agent.predict(obs, deterministic=False)
        assert env.action_masks()[action]
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
    assert info["stopped"] == (action == 48)


def test_the_finished_10e5_run_holds_its_models_and_resumes_with_its_yaml():
    """``agents/training/maskable_ppo_scout2_stop`` holds the finished 10^5-step run (carried over
    several sessions): its final model of ``summary.json``'s steps, its best validated model, and
    a ``--resume`` of the final model with the shipped YAML (a longer ``total_timesteps``) is
    accepted: algorithm, spaces and every key outside ``RESUMABLE`` unchanged."""

    from ctgym.agents.train import _check_resume
    from sb3_contrib import MaskablePPO

    folder = Path(__file__).parents[2] / "agents" / "training" / "maskable_ppo_scout2_stop"
    summary = json.loads((folder / "summary.json").read_text())
    cfg = load_train_config("configs/train/maskable_ppo_scout2_stop.yaml")
    final = MaskablePPO.load(folder / "model.zip", device="cpu")
    assert final.num_timesteps == summary["num_timesteps"] >= cfg.total_timesteps
    evals = np.load(folder / "eval" / "evaluations.npz")
    best_at = evals["timesteps"][int(np.argmax(evals["results"].mean(axis=1)))]
    assert summary["best_val_mean_reward"] == pytest.approx(evals["results"].mean(axis=1).max())
    assert MaskablePPO.load(folder / "best" / "best_model.zip", device="cpu").num_timesteps == best_at
    longer = load_train_config(
        "configs/train/maskable_ppo_scout2_stop.yaml", overrides={"total_timesteps": 2 * cfg.total_timesteps}
    )
    _check_resume(longer, folder / "model.zip", folder, "resume")
