"""Quality figures: exact values on constructed volumes, masks where they belong."""

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from ctgym.config import load_config
from ctgym.ct.physics import ground_truth_volume
from ctgym.errors import GeometryError
from ctgym.geometry import VolumeGeometry
from ctgym.metrics import METRIC_NAMES, gradient_profile, quality_masks, reconstruction_quality
from ctgym.samples import get_sample

FAST = load_config("fast")
GRID = FAST.recon.final_geometry()  # 48^3 voxels of 2.08 mm


@pytest.fixture(scope="module", params=["paper-1", "paper-2"])
def case(request):
    sample = get_sample(request.param)
    return sample, ground_truth_volume(sample, GRID, FAST.physics).cpu().numpy().astype(np.float64)


def test_masks_are_nested_and_never_empty_on_the_fast_final_grid(case):
    sample, _ = case
    m = quality_masks(sample, GRID)
    for name, mask in m._asdict().items():
        assert mask.shape == GRID.shape and mask.any(), name
    holder = sample.holder_mask(GRID)
    assert not (m.region_all & holder).any()
    assert not (m.region & m.absorber).any() and not (m.shell & m.absorber).any()
    assert (m.region <= m.region_all).all() and (m.interior <= m.region).all() and (m.shell <= m.interior).all()
    # Partial volume: every voxel whose centre is in an absorber is marked, and more besides.
    centres = sample.absorber_mask(GRID)
    assert (centres <= m.absorber).all() and m.absorber.sum() > centres.sum()


def test_a_thin_plate_between_voxel_centres_still_has_its_shell():
    # paper-2's 1 mm plate on 6.25 mm voxels: hardly a voxel centre is inside it.
    grid = VolumeGeometry.cube(16, 100.0)
    sample = get_sample("paper-2")
    m = quality_masks(sample, grid)
    assert m.absorber.any() and m.region.any()
    assert m.absorber.sum() >= sample.absorber_mask(grid).sum()


def test_perfect_reconstruction(case):
    sample, truth = case
    q = reconstruction_quality(torch.as_tensor(truth), truth, sample, GRID, with_ssim=True)
    assert q["rmse"] == 0 and q["rmse_all"] == 0 and q["quality"] == 1 and q["streak"] == 0
    assert q["ssim"] == pytest.approx(1.0) and q["ssim_all"] == pytest.approx(1.0)
    assert q["psnr"] is None and "unbounded" in q["missing"]["psnr"]
    assert set(METRIC_NAMES) <= set(q)


def test_empty_reconstruction_and_exact_figures(case):
    sample, truth = case
    m = quality_masks(sample, GRID)
    empty = reconstruction_quality(np.zeros_like(truth), truth, sample, GRID)
    assert empty["quality"] == pytest.approx(0.0, abs=1e-12)
    assert empty["rmse"] == pytest.approx(math.sqrt(np.mean(truth[m.region] ** 2)))
    assert empty["rmse_all"] == pytest.approx(math.sqrt(np.mean(truth[m.region_all] ** 2)))
    off = truth + 0.01  # a constant offset of 0.01 1/mm everywhere
    q = reconstruction_quality(off, truth, sample, GRID)
    peak = truth[m.region].max() - truth[m.region].min()
    assert q["rmse"] == pytest.approx(0.01) and q["streak"] == pytest.approx(0.02)
    assert q["psnr"] == pytest.approx(10 * math.log10(peak**2 / 1e-4))


def test_error_in_the_absorber_leaves_the_headline_figures_alone(case):
    sample, truth = case
    m = quality_masks(sample, GRID)
    wrong = truth.copy()
    wrong[m.absorber] *= 0.5  # the absorber's own value error: hardening, partial volume
    q = reconstruction_quality(wrong, truth, sample, GRID, with_ssim=True)
    assert q["rmse"] == 0 and q["streak"] == 0 and q["ssim"] == pytest.approx(1.0)
    assert q["rmse_all"] > 0 and q["ssim_all"] < 0.999


def test_streak_figure_rises_with_streaks_and_not_with_edge_blur(case):
    sample, truth = case
    _, y, x = np.meshgrid(*(GRID.axis_mm(a) for a in "zyx"), indexing="ij")
    plate = next(p for p in sample.parts if p.material in sample.absorber_materials).shape
    angle = np.arctan2(y - plate.centre_mm[1], x - plate.centre_mm[0])
    streaks = reconstruction_quality(truth + 0.003 * np.cos(12 * angle), truth, sample, GRID)
    blurred = reconstruction_quality(ndimage.gaussian_filter(truth, 0.5), truth, sample, GRID)
    # Both errors are alike in RMSE; only the streaks show in the streak figure.
    assert blurred["rmse"] > 0.5 * streaks["rmse"]
    assert blurred["streak"] < 0.1 * streaks["streak"]
    stronger = reconstruction_quality(truth + 0.006 * np.cos(12 * angle), truth, sample, GRID)
    assert stronger["streak"] == pytest.approx(2 * streaks["streak"], rel=1e-6)


def test_step_edge_gradient_is_its_height_over_the_profile_length():
    grid = VolumeGeometry.cube(40, 40.0)  # 1 mm voxels, centres at +-0.5, +-1.5, ...
    x = grid.axis_mm("x")
    step = np.broadcast_to(np.where(x > 0, 0.02, 0.0), grid.shape).copy()  # a 0.02 1/mm step at x = 0
    # Sampled trilinearly the step is a monotone ramp over one voxel: total variation 0.02.
    assert gradient_profile(step, (-10, 0, 0), (10, 0, 0), grid) == pytest.approx(0.02 / 20, rel=1e-9)
    assert gradient_profile(step, (-10, 3, 2), (10, 3, 2), grid) == pytest.approx(0.02 / 20, rel=1e-9)
    # Blur keeps it monotone: the same figure over a profile that spans the blur.
    blurred = ndimage.gaussian_filter1d(step, 2.0, axis=2)
    assert gradient_profile(blurred, (-15, 0, 0), (15, 0, 0), grid) == pytest.approx(
        (blurred[20, 20, 34:36].mean() - blurred[20, 20, 4:6].mean()) / 30, rel=1e-9
    )
    assert gradient_profile(step, (0.5, -10, 0), (0.5, 10, 0), grid) == 0.0  # along the edge
    ramp = np.broadcast_to(0.01 * x, grid.shape).copy()
    assert gradient_profile(ramp, (-10, 0, 0), (10, 0, 0), grid) == pytest.approx(0.01, rel=1e-9)


def test_gradient_profile_rejects_bad_lines():
    grid = VolumeGeometry.cube(16, 40.0)
    vol = np.zeros(grid.shape)
    with pytest.raises(GeometryError, match="two distinct points"):
        gradient_profile(vol, (1, 2, 3), (1, 2, 3), grid)
    with pytest.raises(GeometryError, match="leaves the grid"):
        gradient_profile(vol, (0, 0, 0), (30, 0, 0), grid)


def test_no_figure_is_nan(case):
    sample, truth = case
    bad = truth.copy()
    bad[quality_masks(sample, GRID).interior.nonzero()[0][0]] = np.nan
    q = reconstruction_quality(bad, truth, sample, GRID, with_ssim=True)
    for name in METRIC_NAMES:
        assert q[name] is None or math.isfinite(q[name]), name
        assert (q[name] is None) == (name in q["missing"]), name
    assert q["rmse"] is None and "NaN" in q["missing"]["rmse"]


def test_shape_mismatch_is_rejected(case):
    sample, truth = case
    with pytest.raises(GeometryError, match="must have one shape"):
        reconstruction_quality(np.zeros((8, 8, 8)), truth, sample, GRID)


def test_masks_given_by_the_caller_are_the_ones_used(case):
    """``masks=`` (a data set's stored masks) gives the figures of the module's own masks; the
    masks of another grid, or of the sample with its absorber cut away, are not ignored."""
    sample, truth = case
    rng = np.random.default_rng(0)
    noisy = truth + 0.002 * rng.standard_normal(truth.shape)
    m = quality_masks(sample, GRID)
    assert reconstruction_quality(noisy, truth, sample, GRID, masks=m) == reconstruction_quality(
        noisy, truth, sample, GRID
    )
    smaller = m._replace(region=m.region & ~m.shell)
    assert reconstruction_quality(noisy, truth, sample, GRID, masks=smaller)["rmse"] != pytest.approx(
        reconstruction_quality(noisy, truth, sample, GRID)["rmse"], rel=1e-9
    )
    coarse = quality_masks(sample, FAST.recon.loop_geometry())
    with pytest.raises(GeometryError, match=r"masks have shape \(32, 32, 32\), the grid \(48, 48, 48\)"):
        reconstruction_quality(noisy, truth, sample, GRID, masks=coarse)


def _label_changes(sample, start, end, n=2001) -> int:
    labels = sample.labels_at(np.linspace(start, end, n))
    return int(np.count_nonzero(np.diff(labels.astype(int))))


@pytest.mark.parametrize(("name", "axis"), [("paper-1", 0), ("paper-2", 1)])
def test_paper_profiles_lie_in_the_papers_slices_across_holes_and_walls(name, axis):
    sample = get_sample(name)
    assert len(sample.profiles) == 3
    plane = {p[0][axis] for p in sample.profiles} | {p[1][axis] for p in sample.profiles}
    if name == "paper-1":  # one YZ slice, the stack axis's
        assert plane == {-3.5}
    for start, end in sample.profiles:
        assert start[axis] == end[axis]  # in a YZ (x fixed) or ZX (y fixed) slice
        assert _label_changes(sample, start, end) >= 3  # across a hole and a wall at least
        labels = sample.labels_at(np.linspace(start, end, 2001))
        assert not np.isin(labels, [sample.label_of(m) for m in sample.absorber_materials]).any()


def test_procedural_profiles_cross_the_objects():
    from ctgym.samples import random_sample

    for seed in range(6):
        sample = random_sample(np.random.default_rng(seed))
        assert len(sample.profiles) == 3
        for start, end in sample.profiles:
            assert max(map(abs, start + end)) <= 50.0
            assert _label_changes(sample, start, end) >= 2, (seed, start, end)
        again = random_sample(np.random.default_rng(seed))
        assert again.profiles == sample.profiles


def test_gradient_figures_of_the_paper_samples_are_finite(case):
    sample, truth = case
    q = reconstruction_quality(truth, truth, sample, GRID)
    for k in (1, 2, 3):
        expected = gradient_profile(truth, *sample.profiles[k - 1], GRID)
        assert q[f"gradient_profile_{k}"] == expected and expected > 0


@pytest.mark.parametrize(
    "profiles",
    [[(0, 0, 0)], [((0, 0, 0), (1, 1))], [((0, 0, 0), (0, 0, 0))], [((0, 0, 0), (60, 0, 0))], "abc"],
)
def test_malformed_profiles_are_rejected(profiles):
    from ctgym.errors import SampleError
    from ctgym.samples import Sample

    base = get_sample("paper-2")
    with pytest.raises(SampleError, match="profile"):
        Sample("p", base.parts, absorber_materials=base.absorber_materials, profiles=profiles)


def test_a_sample_without_profiles_reports_why():
    from ctgym.samples import Sample

    base = get_sample("paper-2")
    bare = Sample("bare", base.parts, absorber_materials=base.absorber_materials)
    truth = ground_truth_volume(bare, GRID, FAST.physics).numpy()
    q = reconstruction_quality(truth, truth, bare, GRID)
    assert q["gradient_profile_1"] is None and "0 line profile" in q["missing"]["gradient_profile_1"]


def test_every_figure_is_finite_on_a_real_tiny_episode():
    from ctgym.envs.robotic_ct_v0 import RoboticCTEnv

    # tiny's loop and scout, with a 32^3 final grid (3.1 mm voxels): fine enough for every mask.
    env = RoboticCTEnv(config="tiny", sample="paper-1", overrides={"recon.final_shape": 32})
    env.reset(seed=1)
    for _ in range(4):
        env.step(int(np.flatnonzero(env.action_masks())[0]))
    metrics = env.session.evaluate_final(with_ssim=True).metrics
    assert metrics["missing"] == {}
    for name in METRIC_NAMES:
        assert math.isfinite(metrics[name]), name
    assert 0 < metrics["quality"] < 1 and 0 < metrics["ssim"] < 1 and metrics["streak"] > 0
