"""L0 absorption scores: analytic shadow of a ball, plate head-on vs edge-on, batching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctgym.config import load_config
from ctgym.ct.score import l0_scores
from ctgym.geometry import VolumeGeometry, rotation_from_direction

SCANNER = load_config("fast").scanner.setup()  # 64 x 64 pixels of 6.75 mm, magnification 4


def _geometry(directions):
    rots = np.stack([rotation_from_direction(d) for d in directions])
    return SCANNER.geometry(rots, np.zeros((len(rots), 3)))


def _ray_distances(geom) -> np.ndarray:
    """``(V, rows, cols)`` distance of each pixel's ray (source -> pixel centre) from the origin."""
    rows, cols = geom.det_shape
    cc = np.arange(cols) - (cols - 1) / 2
    rr = np.arange(rows) - (rows - 1) / 2
    pix = (
        geom.det[:, None, None]
        + cc[None, None, :, None] * geom.u[:, None, None]
        + rr[None, :, None, None] * geom.v[:, None, None]
    )
    d = pix - geom.src[:, None, None]
    return np.linalg.norm(np.cross(geom.src[:, None, None], d), axis=-1) / np.linalg.norm(d, axis=-1)


def test_ball_shadow_matches_ray_distances():
    vg = VolumeGeometry.cube(48, 100.0)
    delta = vg.voxel_size[0]
    radius = 20.0
    c = vg.centres_mm()
    ball = torch.from_numpy((np.linalg.norm(c, axis=-1) <= radius).astype(np.float32) * 0.5)  # (nz, ny, nx)
    geom = _geometry([[1, 0, 0], [0, 1, 0], [0.3, -0.5, 0.8], [0, 0, -1]])
    scores = l0_scores(ball, vg, geom)
    dist = _ray_distances(geom)
    inner = (dist < np.sqrt((radius - delta) ** 2 - delta**2)).sum(axis=(1, 2))
    outer = (dist < radius + np.sqrt(2) * delta).sum(axis=(1, 2))
    assert scores.dtype == np.int64 and scores.shape == (4,)
    assert np.all(inner <= scores) and np.all(scores <= outer), (inner, scores, outer)
    assert inner.min() > 300  # the analytic shadow: pi (1200 tan(asin(20/300)) / 6.75)^2 = 444 pixels


def test_plate_scores_higher_head_on_than_edge_on():
    vg = VolumeGeometry.cube(32, 100.0)
    c = vg.centres_mm()
    # the paper's sample-1 absorber: 4 x 30 x 50 mm (x, y, z), normal along x
    plate = (np.abs(c[..., 0]) <= 2.5) & (np.abs(c[..., 1]) <= 15) & (np.abs(c[..., 2]) <= 25)
    vol = torch.from_numpy(plate.astype(np.float32) * 0.3)
    head_on, edge_y, edge_z, oblique = l0_scores(vol, vg, _geometry([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]))
    assert head_on > 3 * edge_y and head_on > 3 * edge_z
    assert edge_y < oblique < head_on
    # head-on shadow about 30 x 50 mm at the isocentre, 1.6875 mm pixels there: ~527 pixels
    assert 450 < head_on < 900


def test_paper_sample_1_segmented_plate_head_on_scores_highest():
    from ctgym.ct.segment import segment
    from ctgym.samples import get_sample, mu_per_mm

    sample = get_sample("paper-1")
    vg = VolumeGeometry.cube(32, 100.0)
    table = np.array([0.0 if m == "air" else float(mu_per_mm(m, 45.0)) for m in sample.materials], np.float32)
    seg = segment(torch.from_numpy(table[sample.labels(vg)]), sample, vg)
    # the plate's normal is x: head-on along x, edge-on along y (4 x 50 mm) and z (4 x 30 mm)
    head_on, edge_y, edge_z = l0_scores(seg, vg, _geometry([[1, 0, 0], [0, 1, 0], [0, 0, 1]]))
    assert head_on > 3 * max(edge_y, edge_z) and min(edge_y, edge_z) > 0


def test_batched_equals_per_view_and_empty_is_zero():
    vg = VolumeGeometry.cube(24, 100.0)
    rng = np.random.default_rng(0)
    vol = np.zeros(vg.shape, np.float32)
    vol[rng.integers(4, 20, 30), rng.integers(4, 20, 30), rng.integers(4, 20, 30)] = 1.0
    vol_t = torch.from_numpy(vol)
    dirs = rng.normal(size=(5, 3))
    geom = _geometry(dirs)
    batched = l0_scores(vol_t, vg, geom)
    single = np.concatenate([l0_scores(vol_t, vg, geom[i]) for i in range(5)])
    np.testing.assert_array_equal(batched, single)
    assert np.all(batched > 0)
    np.testing.assert_array_equal(l0_scores(torch.zeros(vg.shape), vg, geom), np.zeros(5, np.int64))


def test_crop_gives_the_same_projection_counts():
    vg = VolumeGeometry((40, 36, 33), (2.5, 2.0, 3.0))  # odd and even axes, anisotropic voxels
    vol = torch.zeros(vg.shape)
    vol[30:33, 20:22, 5:12] = 0.7  # off-centre: the symmetric crop keeps the far side
    vol[12, 30, 20] = 0.2
    geom = _geometry(np.random.default_rng(1).normal(size=(6, 3)))
    a = l0_scores(vol, vg, geom, crop=True)
    b = l0_scores(vol, vg, geom, crop=False)
    np.testing.assert_array_equal(a, b)
    assert a.min() > 0
    with pytest.raises(ValueError, match="shape"):
        l0_scores(vol[1:], vg, geom)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    vg = VolumeGeometry.cube(32, 100.0)
    c = vg.centres_mm()
    vol = torch.from_numpy(((np.abs(c[..., 0]) <= 2.5) & (np.abs(c[..., 1]) <= 15)).astype(np.float32))
    geom = _geometry([[1, 0, 0], [0, 1, 0], [1, 1, 1]])
    cpu = l0_scores(vol, vg, geom)
    gpu = l0_scores(vol.cuda(), vg, geom)
    assert np.abs(cpu - gpu).max() <= 2  # float32 rounding on a footprint's edge may differ
