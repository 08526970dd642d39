"""Hostile configuration input: every bad value is a ``ConfigError`` naming the key, and nothing is written."""

import os

import pytest
import torch

from ctgym.config import load_config, torch_device
from ctgym.errors import ConfigError

CASES = {
    "photons inf": ({"physics.photons_per_pixel": float("inf")}, ["physics.photons_per_pixel", "finite"]),
    "photons 1e-300": ({"physics.photons_per_pixel": 1e-300}, ["physics.photons_per_pixel", "greater than"]),
    "penalty inf": ({"env.invalid_penalty": float("inf")}, ["env.invalid_penalty", "finite"]),
    "extent nan": ({"recon.extent_mm": float("nan")}, ["recon.extent_mm", "finite"]),
    "extent inf": ({"recon.extent_mm": float("inf")}, ["recon.extent_mm", "finite"]),
    "sdd inf": ({"scanner.sdd_mm": float("inf")}, ["scanner.sdd_mm", "finite"]),
    "isocentre nan": ({"robot.isocentre_m": [float("nan"), 0.0, 0.45]}, ["robot.isocentre_m", "finite"]),
    "isocentre far": ({"robot.isocentre_m": [50.0, 0.0, 0.45]}, ["robot.isocentre_m", "2 m"]),
    "noise seed": ({"physics.noise_seed": -1}, ["physics.noise_seed", "greater than"]),
    "device tpu": ({"device": "tpu"}, ["device", "'tpu'", "cpu, cuda"]),
    "device typo": ({"device": "cuda:x"}, ["device", "cuda:N"]),
}


@pytest.mark.parametrize("overrides, words", CASES.values(), ids=CASES.keys())
def test_bad_value_names_key(overrides, words, tmp_path):
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(ConfigError) as exc:
        load_config("tiny", overrides)
    for w in words:
        assert w in str(exc.value)
    assert sorted(os.listdir(tmp_path)) == before


FILES = {
    "empty": (b"", ["empty"]),
    "only a comment": (b"# nothing here\n", ["empty"]),
    "not utf-8": (b"name: caf\xe9\n", ["not UTF-8", "0xe9"]),
    "a list": (b"- 1\n- 2\n", ["mapping", "list"]),
    "inf in file": (b"physics:\n  photons_per_pixel: .inf\n", ["physics.photons_per_pixel", "finite"]),
}


@pytest.mark.parametrize("content, words", FILES.values(), ids=FILES.keys())
def test_bad_file_is_refused(content, words, tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        load_config(str(path))
    for w in words:
        assert w in str(exc.value)
    assert os.listdir(tmp_path) == ["cfg.yaml"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_unavailable_cuda_says_how_to_run_on_the_cpu():
    paper = load_config("paper")  # reading it is fine; using it is not
    with pytest.raises(ConfigError) as exc:
        torch_device(paper)
    msg = str(exc.value)
    assert "'cuda'" in msg and "device: cpu" in msg and "recon.final_shape" in msg and "physics.supersample" in msg
    assert torch_device(load_config("paper", {"device": "cpu"})) == torch.device("cpu")  # overrides repair it
