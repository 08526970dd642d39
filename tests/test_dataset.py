"""The measurement data set: an episode served from it equals one simulated live, figure for figure."""

import json
import time

import numpy as np
import pytest
import torch

import ctgym
from ctgym import metrics
from ctgym.acquisition import PHASES, Acquired, AcquisitionSession
from ctgym.cli import main
from ctgym.config import load_config
from ctgym.ct import ground_truth
from ctgym.dataset import FORMAT_FILE, FORMAT_VERSION, MeasurementStore, SampleMeasurements
from ctgym.dataset_build import build_dataset
from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.errors import ConfigError
from ctgym.samples import get_sample


def _episode(env, seed: int):
    """Observations, rewards and infos of an episode of random valid poses (actions seeded like build_dataset's)."""
    obs, info = env.reset(seed=seed, options={"sample": "random:train:5"})
    rng = np.random.default_rng(seed)
    trace = [(obs, 0.0, info)]
    done = False
    while not done:
        obs, reward, term, trunc, info = env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))
        trace.append((obs, reward, info))
        done = term or trunc
    return trace


def _assert_same(a, b):
    assert len(a) == len(b)
    for (obs_a, r_a, info_a), (obs_b, r_b, info_b) in zip(a, b, strict=True):
        assert r_a == r_b
        for k in obs_a:
            np.testing.assert_array_equal(obs_a[k], obs_b[k], err_msg=k)
        assert info_a.keys() == info_b.keys()
        for k in info_a:
            np.testing.assert_array_equal(np.asarray(info_a[k], dtype=object), np.asarray(info_b[k], dtype=object))


def test_served_episode_equals_live_one_and_build_resumes(micro, tmp_path):
    live_env = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro)
    live = _episode(live_env, seed=3)
    summary = build_dataset("tiny", "random:train:5", tmp_path / "ds", seed=3, progress=False, overrides=micro)
    assert summary["built"] == 1 and summary["entries"] > 0

    served_env = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro, measurement_store=str(tmp_path / "ds"))
    served = _episode(served_env, seed=3)
    cache = served_env.session._cache
    assert served_env.session.scout_replayed  # the scout scan came whole from the data set ...
    assert cache.hits > 0 and cache.misses == 0  # ... and every loop image too
    _assert_same(live, served)
    assert served_env.final_quality() == live_env.final_quality()

    # resumable: a built sample is skipped; the CLI says so and exits 0
    again = build_dataset("tiny", "random:train:5", tmp_path / "ds", seed=3, progress=False, overrides=micro)
    assert again["built"] == 0 and again["skipped"] == 1 and again["entries"] == summary["entries"]
    store = MeasurementStore(tmp_path / "ds", served_env.config)
    built = json.loads((store.folder / get_sample("random:train:5").key / "built.json").read_text())
    assert built["sample"] == "random:5" and built["episodes"] == 1


def test_the_samples_truth_and_masks_are_served_from_the_data_set(micro, tmp_path):
    """A process that never saw the sample (its in-memory caches empty) reads the ground truth and
    the quality masks from the data set instead of building them; they are the built ones."""
    build_dataset("tiny", "random:train:5", tmp_path / "ds", seed=3, progress=False, overrides=micro)
    metrics._MASKS.clear()
    ground_truth._TRUTH.clear()
    env = RoboticCTEnv(config="tiny", sample="random:train:5", overrides=micro, measurement_store=str(tmp_path / "ds"))
    env.reset(seed=3)
    assert len(metrics._MASKS) == 0 and len(ground_truth._TRUTH) == 0  # nothing was built
    served = env.session.reference
    built = AcquisitionSession(env.config, get_sample("random:train:5"), np.random.default_rng(0)).reference
    for name, volume in served._asdict().items():
        if isinstance(volume, torch.Tensor):  # the truth (and any reference volume)
            torch.testing.assert_close(volume, getattr(built, name), rtol=0, atol=0, msg=name)
    for got, want in ((served.masks_loop, built.masks_loop), (served.masks_final, built.masks_final)):
        for name in got._fields:
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
            assert not getattr(got, name).flags.writeable  # shared like ctgym.metrics' own
    assert served.masks_loop.shell.shape == env.session.loop_vol.shape
    assert served.masks_final.shell.shape == env.session.final_vol.shape


def test_dataset_cli_errors_exit_2(tmp_path):
    assert main(["dataset", "build", "--config", "nope", "--samples", "random:val:0", "--out", str(tmp_path)]) == 2
    assert main(["dataset", "build", "--config", "tiny", "--samples", "random:val:999", "--out", str(tmp_path)]) == 2


def test_replayed_scout_gives_the_live_episode_of_any_seed(micro, tmp_path):
    """The scout scan stored by an episode of one seed replays into the live episode of another:
    same poses, images, scores, rewards, and the episode's generator advanced as the live scan's."""
    build_dataset("tiny", "random:train:5", tmp_path / "ds", seed=3, progress=False, overrides=micro)
    served_env = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro, measurement_store=str(tmp_path / "ds"))
    live_env = RoboticCTEnv(config="tiny", sample="paper-1", overrides=micro)
    t0 = time.perf_counter()
    served = _episode(served_env, seed=11)
    served_s = time.perf_counter() - t0
    live = _episode(live_env, seed=11)
    assert served_env.session.scout_replayed and not live_env.session.scout_replayed
    _assert_same(live, served)
    assert served_env.np_random.random() == live_env.np_random.random()

    # the phase timings (scripts/bench_env.py --breakdown): the replay shows as "restore"; no
    # phase is counted inside another, so together they fit in the episode's wall time
    timings = served_env.session.timings
    phases = {"reference", "restore", "ik", "motion", "image", "reconstruct", "rescore", "quality"}
    assert set(timings) == phases == set(PHASES)
    assert all(t > 0 for t in timings.values())
    assert sum(timings.values()) < served_s
    assert live_env.session.timings["restore"] < 0.1 * live_env.session.timings["image"]  # a miss only


def test_scout_with_hardware_faults_is_never_replayed(micro, tmp_path):
    """Faults make the scan depend on the episode's generator: nothing is stored or replayed."""
    faulty = {**micro, "robot.hardware_failure_prob": 0.2}
    env = RoboticCTEnv(config="tiny", sample="random:train:5", overrides=faulty, measurement_store=str(tmp_path))
    for seed in (0, 1):
        env.reset(seed=seed)
        assert env.session.scout_key() is None and not env.session.scout_replayed


def _acquired(value: float) -> Acquired:
    image = torch.full((2, 3), value)
    return Acquired(image, image, image, image, None, None, None)


def test_entries_differing_only_in_roll_or_noise_seed_read_back_their_own_image(tmp_path):
    """Keys as ``AcquisitionSession._attempt`` makes them, (sample key, direction, roll[, noise
    seed]): an entry is found under its whole key only, by another reader of the folder too."""
    store = MeasurementStore(tmp_path / "ds", load_config("tiny")).for_sample("paper-1")
    direction = (0.6, 0.0, 0.8)
    keys = [
        ("paper-1", direction, 0.25),
        ("paper-1", direction, -0.5),  # another roll
        ("paper-1", direction, 0.25, 1),  # another noise seed
        ("paper-1", direction, 0.25, 2),
    ]
    for i, key in enumerate(keys):
        store[key] = (_acquired(i), 0.1 * i, None)
    reader = SampleMeasurements(store.folder, "cpu")
    assert len(reader) == len(keys)
    for i, key in enumerate(keys):
        acquired, reprojection_px, failure = reader.get(key)
        assert float(acquired.final_image[0, 0]) == i and reprojection_px == 0.1 * i and failure is None, key
    assert reader.get(("paper-1", direction, 0.25, 3)) is None and reader.hits == len(keys)


def _old_layout(root):
    """A data set as ctgym wrote it before format versions: entries, no ctgym-dataset.json."""
    entries = root / "0123456789abcdef" / "paper-1"
    entries.mkdir(parents=True)
    torch.save({"key": "k", "acquired": None, "reprojection_px": None, "failure": None}, entries / f"{'0' * 32}.pt")
    (entries / "built.json").write_text(json.dumps({"sample": "paper-1", "episodes": 1, "steps": 3}))


def test_a_data_set_of_another_format_is_refused_with_how_to_rebuild_it(tmp_path, capsys):
    cfg = load_config("tiny")
    old = tmp_path / "old"
    _old_layout(old)
    with pytest.raises(ConfigError) as refused:
        MeasurementStore(old, cfg)
    message = str(refused.value)
    assert repr(str(old)) in message and "before data-set versions" in message
    assert f"reads version {FORMAT_VERSION}" in message and "ctgym dataset build" in message and "Delete" in message
    assert not (old / FORMAT_FILE).exists()  # refused, not adopted
    with pytest.raises(ConfigError, match="ctgym dataset build"):
        RoboticCTEnv(config="tiny", sample="paper-1", measurement_store=str(old))

    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="is not a folder"):
        MeasurementStore(tmp_path / "file", cfg)

    other = tmp_path / "other"
    _old_layout(other)
    (other / FORMAT_FILE).write_text(json.dumps({"format_version": FORMAT_VERSION - 1, "ctgym_version": "0.0.1"}))
    with pytest.raises(ConfigError, match=rf"version {FORMAT_VERSION - 1} \(written by ctgym 0.0.1\)"):
        MeasurementStore(other, cfg)

    # the CLI: one line naming the folder, exit 2, before any episode is played
    for folder in (old, other):
        args = ["dataset", "build", "--config", "tiny", "--samples", "random:val:0", "--out", str(folder), "--quiet"]
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ctgym: error:") and str(folder) in err[0], err
        assert "ctgym dataset build" in err[0]


def test_new_and_empty_folders_become_data_sets_of_this_format(tmp_path):
    cfg = load_config("tiny")
    (tmp_path / "empty").mkdir()
    for root in (tmp_path / "new", tmp_path / "empty"):
        MeasurementStore(root, cfg).for_sample("paper-1")[("paper-1", (0.0, 0.0, 1.0), 0.0)] = (_acquired(1), 0.5, None)
        info = json.loads((root / FORMAT_FILE).read_text())
        assert info == {"format_version": FORMAT_VERSION, "ctgym_version": ctgym.__version__}
        store = MeasurementStore(root, cfg)  # reopened with its entries: accepted
        assert store.for_sample("paper-1").get(("paper-1", (0.0, 0.0, 1.0), 0.0))[1] == 0.5
