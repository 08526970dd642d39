"""Quality figures: exact values on constructed volumes, masks where they belong."""

import numpy as np
import pytest
import torch

from ctgym.config import load_config
from ctgym.ct.physics import ground_truth_volume
from ctgym.geometry import VolumeGeometry
from ctgym.metrics import profile_sharpness, quality_masks, reconstruction_quality
from ctgym.samples import get_sample

GRID = VolumeGeometry.cube(32, 100.0)


@pytest.fixture(scope="module")
def truth():
    return ground_truth_volume(get_sample("paper-1"), GRID, load_config("fast").physics).cpu().numpy()


def test_perfect_and_empty_reconstructions(truth):
    sample = get_sample("paper-1")
    perfect = reconstruction_quality(torch.as_tensor(truth), truth, sample, GRID, with_ssim=True)
    assert perfect["rmse_sample"] == 0 and perfect["quality"] == 1 and perfect["ssim"] == pytest.approx(1.0)
    empty = reconstruction_quality(np.zeros_like(truth), truth, sample, GRID)
    assert empty["quality"] == pytest.approx(0.0, abs=1e-12)
    region, _ = quality_masks(sample, GRID)
    assert empty["rmse_sample"] == pytest.approx(float(np.sqrt(np.mean(truth[region].astype(float) ** 2))))


def test_shell_surrounds_the_absorber_and_excludes_it():
    sample = get_sample("paper-1")
    region, shell = quality_masks(sample, GRID)
    absorber = sample.absorber_mask(GRID)
    assert shell.any() and not (shell & absorber).any() and not (shell & sample.holder_mask(GRID)).any()
    assert not (region & sample.holder_mask(GRID)).any()


def test_error_only_in_the_shell_shows_in_the_shell_figure(truth):
    sample = get_sample("paper-1")
    _, shell = quality_masks(sample, GRID)
    streaky = truth.copy()
    streaky[shell] += 0.05
    q = reconstruction_quality(streaky, truth, sample, GRID)
    assert q["rmse_absorber_shell"] == pytest.approx(0.05, rel=1e-6)
    assert 0 < q["rmse_sample"] < 0.05


def test_profile_sharpness_of_a_linear_ramp_is_its_slope():
    grid = VolumeGeometry.cube(40, 40.0)
    x = grid.axis_mm("x")
    vol = np.broadcast_to(0.01 * x, grid.shape).copy()  # d/dx = 0.01 per mm
    assert profile_sharpness(vol, (-10, 0, 0), (10, 0, 0), grid) == pytest.approx(0.01, rel=1e-6)
    assert profile_sharpness(vol, (0, -10, 0), (0, 10, 0), grid) == pytest.approx(0.0, abs=1e-12)


def test_shape_mismatch_is_rejected(truth):
    with pytest.raises(ValueError, match="must have one shape"):
        reconstruction_quality(np.zeros((8, 8, 8)), truth, get_sample("paper-1"), GRID)
