"""Segmentation: the paper's threshold rule on an analytic phantom, and paper sample 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctgym.ct.segment import segment, segmentation_regions
from ctgym.geometry import VolumeGeometry

VG = VolumeGeometry.cube(32, 100.0)  # 3.125 mm voxels
HOLDER, SPHERE, OBJECT = 0.01, 0.10, 0.02  # 1/mm


class _Phantom:
    """A stand-in with the ``Sample`` members ``segment`` reads: a holder stem along -z carrying
    four spheres, and a sample block above it."""

    sphere_radius_mm = 4.0
    sphere_centres_mm = np.array([[-12.0, 0, -30], [12.0, 0, -30], [0, -12.0, -36], [0, 12.0, -24]])

    def _c(self, vg):
        return vg.centres_mm()  # (nz, ny, nx, 3)

    def _spheres(self, vg):
        c = self._c(vg)
        return np.any(np.linalg.norm(c[..., None, :] - self.sphere_centres_mm, axis=-1) <= self.sphere_radius_mm, -1)

    def holder_mask(self, vg):
        c = self._c(vg)
        stem = (np.hypot(c[..., 0], c[..., 1]) <= 14) & (c[..., 2] <= -20) & (c[..., 2] >= -45)
        return stem | self._spheres(vg)

    def sample_mask(self, vg):
        c = self._c(vg)
        return (np.abs(c[..., 0]) <= 25) & (np.abs(c[..., 1]) <= 25) & (c[..., 2] > -15) & (c[..., 2] <= 40)

    def volume(self, vg) -> np.ndarray:
        vol = np.zeros(vg.shape, np.float32)
        vol[self.holder_mask(vg)] = HOLDER
        vol[self._spheres(vg)] = SPHERE
        vol[self.sample_mask(vg)] = OBJECT
        return vol

    def plate(self, vg) -> np.ndarray:
        c = self._c(vg)
        return (np.abs(c[..., 0] - 10) <= 3) & (np.abs(c[..., 1]) <= 15) & (np.abs(c[..., 2] - 10) <= 20)


PH = _Phantom()


def _expected_threshold(upper: float, lower: float, below: float, n: int = 64) -> float:
    """The first of ``n`` descending thresholds from ``upper`` to ``lower`` under ``below``."""
    t = np.linspace(upper, lower, n)
    return float(t[np.argmax(t < below)])


def test_threshold_between_holder_and_spheres_finds_the_plate():
    vol = PH.volume(VG)
    vol[PH.plate(VG)] = 0.07
    seg = segment(torch.from_numpy(vol), PH, VG)
    assert seg.holder_value == pytest.approx(HOLDER) and seg.sphere_value == pytest.approx(SPHERE)
    lower = HOLDER + (SPHERE - HOLDER) / 4
    assert seg.upper == pytest.approx(SPHERE) and seg.lower == pytest.approx(lower)
    assert seg.threshold == pytest.approx(_expected_threshold(SPHERE, lower, 0.07), rel=1e-6)
    got = seg.volume.numpy()
    np.testing.assert_array_equal(got != 0, PH.plate(VG))
    np.testing.assert_array_equal(got[got != 0], np.float32(0.07))
    assert seg.n_voxels == PH.plate(VG).sum() and seg.volume.dtype == torch.float32


def test_spheres_are_blacked_out_and_no_absorber_gives_the_lower_limit():
    vol = torch.from_numpy(PH.volume(VG))
    seg = segment(vol, PH, VG)
    assert seg.n_voxels == 0 and not seg.volume.any()
    assert seg.threshold == pytest.approx(HOLDER + (SPHERE - HOLDER) / 4)


def test_sample_brighter_than_spheres_raises_the_upper_limit():
    vol = PH.volume(VG)
    vol[PH.plate(VG)] = 0.3
    seg = segment(torch.from_numpy(vol), PH, VG)
    assert seg.upper == pytest.approx(0.3) and seg.lower == pytest.approx(HOLDER + (0.3 - HOLDER) / 4)
    np.testing.assert_array_equal(seg.volume.numpy() != 0, PH.plate(VG))


def test_min_fraction_moves_the_threshold_down():
    vol = PH.volume(VG)
    plate = PH.plate(VG)
    vol[plate] = 0.06
    hot = tuple(np.argwhere(plate)[0])
    vol[hot] = 0.09  # one voxel brighter than the rest of the plate
    small = segment(torch.from_numpy(vol), PH, VG, min_fraction=1e-9)
    assert small.n_voxels == 1 and small.volume[hot] == pytest.approx(0.09)
    # 0.0005 % of 32^3 voxels is 0.16: one voxel is enough; ask for 10 voxels instead
    big = segment(torch.from_numpy(vol), PH, VG, min_fraction=10 / vol.size)
    assert big.n_voxels == plate.sum()
    assert big.threshold == pytest.approx(_expected_threshold(SPHERE, HOLDER + (SPHERE - HOLDER) / 4, 0.06), rel=1e-6)


def test_holder_region_is_dilated_by_one_voxel():
    vol = PH.volume(VG)
    holder = PH.holder_mask(VG)
    k, j, i = np.argwhere(holder & ~PH._spheres(VG))[0]
    vol[k - 1, j, i] = 0.09  # a bright voxel just next to the holder: blurred holder, not sample
    seg = segment(torch.from_numpy(vol), PH, VG)
    assert not holder[k - 1, j, i] and seg.volume[k - 1, j, i] == 0


def test_sphere_masks_and_nearest_voxels():
    vg = VolumeGeometry((31, 27, 33), (3.0, 3.5, 2.5))  # no centre halfway between voxels
    regions = segmentation_regions(PH, vg)
    c = vg.centres_mm()
    dist = np.linalg.norm(c[..., None, :] - PH.sphere_centres_mm, axis=-1)  # (nz, ny, nx, S)
    spheres = np.any(dist <= PH.sphere_radius_mm, -1)
    near = torch.nn.functional.max_pool3d(torch.from_numpy(spheres.astype(np.float32))[None, None], 3, 1, 1)[0, 0]
    np.testing.assert_array_equal(regions.holder_body.numpy(), PH.holder_mask(vg) & ~(near.numpy() > 0))
    nearest = np.array([np.unravel_index(np.argmin(dist[..., i]), vg.shape) for i in range(4)])
    np.testing.assert_array_equal(regions.sphere_voxels.numpy(), nearest)


def test_precomputed_regions_give_the_same_result_and_shape_checks():
    vol = PH.volume(VG)
    vol[PH.plate(VG)] = 0.05
    t = torch.from_numpy(vol)
    a = segment(t, PH, VG)
    b = segment(t, PH, VG, regions=segmentation_regions(PH, VG))
    assert a.threshold == b.threshold and torch.equal(a.volume, b.volume)
    with pytest.raises(ValueError, match="shape"):
        segment(t[:-1], PH, VG)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    vol = PH.volume(VG)
    vol[PH.plate(VG)] = 0.07
    cpu = segment(torch.from_numpy(vol), PH, VG)
    gpu = segment(torch.from_numpy(vol).cuda(), PH, VG)
    assert gpu.volume.is_cuda and gpu.threshold == pytest.approx(cpu.threshold)
    assert torch.equal(gpu.volume.cpu(), cpu.volume)


# ---- the paper's sample 1 ---------------------------------------------------------------------
def _mu_volume(sample, vg: VolumeGeometry, energy_kev: float = 45.0) -> np.ndarray:
    """``(nz, ny, nx)`` float32 attenuation of each voxel's material at one energy, 1/mm."""
    from ctgym.samples import mu_per_mm

    table = np.array([0.0 if m == "air" else float(mu_per_mm(m, energy_kev)) for m in sample.materials])
    return table[sample.labels(vg)].astype(np.float32)


def _blur(vol: np.ndarray, passes: int = 2) -> np.ndarray:
    """Separable [1, 2, 1] / 4 smoothing along each axis: the partial volume of a coarse recon."""
    out = vol.astype(np.float64)
    for _ in range(passes):
        for ax in range(3):
            out = 0.5 * out + 0.25 * (np.roll(out, 1, ax) + np.roll(out, -1, ax))
    return out.astype(np.float32)


@pytest.fixture(scope="module")
def paper1():
    from ctgym.samples import get_sample

    return get_sample("paper-1")


def test_paper_sample_1_ground_truth_segments_the_plate_not_the_holder(paper1):
    vol = _mu_volume(paper1, VG)
    seg = segment(torch.from_numpy(vol), paper1, VG)
    got = seg.volume.numpy() != 0
    plate = paper1.absorber_mask(VG)
    holder = paper1.holder_mask(VG)
    assert seg.n_voxels == got.sum() > 0
    assert not (got & holder).any()
    assert not (got & ~plate).any()  # nothing but the plate: the PMMA objects stay below
    # the plate stands on the holder: only its bottom layer touches the one-voxel blackout
    assert got.sum() >= 0.8 * plate.sum()
    assert seg.holder_value < seg.threshold < seg.upper


def test_paper_sample_1_blurred_reconstruction_segments_the_plate_not_the_holder(paper1):
    # a coarse reconstruction's partial volume and noise: the one-voxel plate drops to about half
    rng = np.random.default_rng(0)
    vol = torch.from_numpy(_blur(_mu_volume(paper1, VG)) + rng.normal(0, 0.002, VG.shape).astype(np.float32))
    plate = paper1.absorber_mask(VG)
    holder = paper1.holder_mask(VG)
    # the paper's 0.0005 % is a single voxel of 32^3: the brightest plate voxels
    seg = segment(vol, paper1, VG)
    got = seg.volume.numpy() != 0
    assert 1 <= seg.n_voxels and not (got & ~plate).any()
    # asking for 0.2 % (66 voxels) lowers the threshold into the plate, still not into the holder
    seg = segment(vol, paper1, VG, min_fraction=2e-3)
    got = seg.volume.numpy() != 0
    assert seg.n_voxels >= 66 and (got & plate).sum() >= 0.95 * seg.n_voxels
    assert not (got & holder).any()


def test_paper_sample_1_reconstruction_segments_the_plate_not_the_holder(paper1):
    """A real coarse reconstruction (48 noisy views, simulated on a finer grid, a few CG steps)."""
    from ctgym.config import load_config
    from ctgym.ct.projector import forward_project
    from ctgym.ct.reconstruct import reconstruct
    from ctgym.geometry import rotation_from_direction
    from ctgym.sphere import ScoreMap

    fine = VolumeGeometry.cube(64, 100.0)
    dirs = ScoreMap(2).directions()  # 48 directions over the whole sphere
    rots = np.stack([rotation_from_direction(d) for d in dirs])
    geom = load_config("fast").scanner.setup().geometry(rots, np.zeros((len(dirs), 3)))
    proj = forward_project(torch.from_numpy(_mu_volume(paper1, fine)), fine, geom)  # (48, 64, 64)
    proj += torch.from_numpy(np.random.default_rng(1).normal(0, 0.01, proj.shape).astype(np.float32))
    rec = reconstruct(proj, VG, geom, iterations=6)
    plate, holder = paper1.absorber_mask(VG), paper1.holder_mask(VG)
    for min_fraction in (5e-6, 2e-3):
        seg = segment(rec, paper1, VG, min_fraction=min_fraction)
        got = seg.volume.numpy() != 0
        assert seg.n_voxels >= max(1, min_fraction * VG.n_voxels)
        assert (got & plate).sum() >= 0.95 * seg.n_voxels and not (got & holder).any()
        assert seg.holder_value < seg.lower < seg.threshold < seg.upper
