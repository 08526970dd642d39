"""The cone-beam projector pair: adjointness, analytic line integrals, conventions, devices."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctgym.ct.projector import Projector, back_project, forward_project
from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, ScannerSetup, VolumeGeometry, rotation_from_direction

# Directions that make x, y and z dominant, plus oblique ones near the 45 deg seams.
DIRECTIONS = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (1, -0.3, 0.5), (-0.2, 0.1, -1), (0.7, -0.7, 0.1)]


def _views(directions, *, sod=150.0, sdd=450.0, rows=24, cols=30, pixel=4.0, roll=0.3, offset=(0.0, 0.0, 0.0)):
    scanner = ScannerSetup(sod, sdd, rows, cols, pixel)
    rots = np.stack([rotation_from_direction(d, roll * (i + 1)) for i, d in enumerate(directions)])
    return scanner.geometry(rots, np.asarray(offset, dtype=float))


def _ray(src, target, n_ray_px=1):
    """A one-pixel 'detector' whose centre lies on the line src -> target, far beyond it."""
    src = np.asarray(src, dtype=float)
    d = np.asarray(target, dtype=float) - src
    d /= np.linalg.norm(d)
    a = np.cross(d, [0.3, 0.5, 0.8])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    return ConeBeamGeometry(src, src + 1000.0 * d, a, b, (n_ray_px, n_ray_px))


def _adjoint_mismatch(vol_geom, geom, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(vol_geom.shape, generator=g)
    y = torch.randn((geom.n_views, *geom.det_shape), generator=g)
    lhs = (forward_project(x, vol_geom, geom).double() * y.double()).sum()
    rhs = (x.double() * back_project(y, vol_geom, geom).double()).sum()
    return abs(lhs - rhs).item() / max(abs(lhs).item(), abs(rhs).item())


@pytest.mark.parametrize(
    "vol_geom",
    [VolumeGeometry((20, 24, 28), (1.1, 0.9, 1.0)), VolumeGeometry((17, 16, 9), (1.0, 1.25, 2.5))],
    ids=["non-cubic", "anisotropic"],
)
def test_adjoint_matches_inner_products(vol_geom):
    geom = _views(DIRECTIONS)
    axes = {c.axis for c in Projector(vol_geom, geom).chunks}
    assert axes == {0, 1, 2}, "the test must exercise all three dominant axes"
    assert _adjoint_mismatch(vol_geom, geom) <= 1e-4


def test_adjoint_with_truncated_rays():
    """A source inside the volume's slab: the slice cut-off must be transposed as well."""
    vol_geom = VolumeGeometry((16, 16, 16), 2.0)
    geom = _views(DIRECTIONS[:4], sod=20.0, sdd=60.0, pixel=3.0)
    assert any(c.t_range is not None for c in Projector(vol_geom, geom).chunks)
    assert _adjoint_mismatch(vol_geom, geom, seed=1) <= 1e-4


def test_ones_volume_gives_axis_chord_exactly():
    """A ray along x through the centre of a 40 mm cube crosses 20 slices of 2 mm."""
    vol_geom = VolumeGeometry((20, 20, 20), 2.0)
    p = forward_project(torch.ones(vol_geom.shape), vol_geom, _ray((-300.0, 0, 0), (0, 0, 0)))
    assert p.shape == (1, 1, 1)
    assert p.item() == pytest.approx(40.0, rel=1e-6)


def test_line_integral_stops_at_the_source():
    """A source at the centre of the cube: only the half from the source onward counts."""
    vol_geom = VolumeGeometry((20, 20, 20), 2.0)
    p = forward_project(torch.ones(vol_geom.shape), vol_geom, _ray((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    assert p.item() == pytest.approx(20.0, rel=1e-6)


def _smooth_ball(vol_geom, radius):
    """f(r) = (1 - r^2/R^2)^2 inside R: line integral at distance b is (16/15) L^5 / R^4, L^2 = R^2 - b^2."""
    c = vol_geom.centres_mm()
    r2 = (c**2).sum(-1) / radius**2
    return torch.as_tensor(np.where(r2 < 1, (1 - r2) ** 2, 0.0), dtype=torch.float32)


def _smooth_ball_integral(radius, b):
    half = np.sqrt(max(radius**2 - b**2, 0.0))
    return 16.0 / 15.0 * half**5 / radius**4


OBLIQUE = [(1.0, 0.4, 0.2), (0.3, -1.0, 0.6), (0.5, 0.5, -1.0), (1.0, 1.0, 1.0)]


@pytest.mark.parametrize("direction", OBLIQUE)
def test_ball_chords_match_analytic_lengths(direction):
    """A voxelised ball of ones: the central chord is 2R and an off-centre chord 2 sqrt(R^2 - b^2)."""
    vol_geom = VolumeGeometry((64, 64, 64), 0.5)
    radius = 12.0
    ball = torch.as_tensor((vol_geom.centres_mm() ** 2).sum(-1) <= radius**2, dtype=torch.float32)
    d = np.asarray(direction) / np.linalg.norm(direction)
    src = -200.0 * d
    perp = np.cross(d, [0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.cross(d, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    b = 8.0
    central = forward_project(ball, vol_geom, _ray(src, (0, 0, 0))).item()
    off = forward_project(ball, vol_geom, _ray(src, b * perp)).item()
    # The off-centre ray's distance from the centre is b * |cos| of its small tilt.
    b_ray = np.linalg.norm(np.cross(b * perp - src, src)) / np.linalg.norm(b * perp - src)
    assert central == pytest.approx(2 * radius, rel=0.03)
    assert off == pytest.approx(2 * np.sqrt(radius**2 - b_ray**2), rel=0.03)


@pytest.mark.parametrize("direction", OBLIQUE)
def test_smooth_ball_integrals_are_accurate(direction):
    """A smooth ball has no voxelisation error to hide behind: 1 % on every ray of a cone view."""
    vol_geom = VolumeGeometry((40, 44, 48), (1.0, 0.9, 0.8))
    radius = 15.0
    geom = _views([direction], sod=120.0, sdd=360.0, rows=21, cols=21, pixel=4.5, roll=0.2, offset=(0, 0, 0))
    proj = forward_project(_smooth_ball(vol_geom, radius), vol_geom, geom)[0].double().numpy()
    rows, cols = geom.det_shape
    cc, rr = np.meshgrid(np.arange(cols) - (cols - 1) / 2, np.arange(rows) - (rows - 1) / 2)
    pix = geom.det[0] + cc[..., None] * geom.u[0] + rr[..., None] * geom.v[0]  # (rows, cols, 3)
    s = geom.src[0]
    dirs = pix - s
    b = np.linalg.norm(np.cross(dirs, -s), axis=-1) / np.linalg.norm(dirs, axis=-1)  # ray distance from origin
    expected = np.vectorize(lambda bb: _smooth_ball_integral(radius, bb))(b)
    peak = _smooth_ball_integral(radius, 0.0)
    assert expected.max() > 0.9 * peak and (expected == 0).any(), "the view must cover centre and outside"
    np.testing.assert_allclose(proj, expected, atol=0.01 * peak)


def test_voxel_centres_sit_at_index_positions():
    """An impulse at voxel (k, j, i) projects to the image of its centre (no half-voxel shift)."""
    vol_geom = VolumeGeometry((12, 14, 16), (2.0, 1.5, 1.0))
    idx = (3, 9, 11)
    vol = torch.zeros(vol_geom.shape)
    vol[idx] = 1.0
    centre = np.array([vol_geom.axis_mm("x")[idx[2]], vol_geom.axis_mm("y")[idx[1]], vol_geom.axis_mm("z")[idx[0]]])
    geom = _views(DIRECTIONS, sod=150.0, sdd=600.0, rows=80, cols=80, pixel=1.0)
    proj = forward_project(vol, vol_geom, geom).double().numpy()
    rows, cols = geom.det_shape
    for view in range(geom.n_views):
        img = proj[view]
        assert img.sum() > 0
        r_c = (img.sum(1) @ np.arange(rows)) / img.sum(), (img.sum(0) @ np.arange(cols)) / img.sum()
        # Pinhole projection of the centre onto the detector plane.
        s, det, u, v = geom.src[view], geom.det[view], geom.u[view], geom.v[view]
        n = np.cross(u, v)
        hit = s + (centre - s) * np.dot(det - s, n) / np.dot(centre - s, n)
        c = np.dot(hit - det, u) / np.dot(u, u) + (cols - 1) / 2
        r = np.dot(hit - det, v) / np.dot(v, v) + (rows - 1) / 2
        assert abs(r_c[0] - r) < 0.1 and abs(r_c[1] - c) < 0.1, (view, r_c, (r, c))


def test_chunking_does_not_change_the_result():
    vol_geom = VolumeGeometry((18, 20, 22), 1.0)
    geom = _views(DIRECTIONS[:5])
    g = torch.Generator().manual_seed(3)
    x = torch.rand(vol_geom.shape, generator=g)
    y = torch.rand((geom.n_views, *geom.det_shape), generator=g)
    whole, tiny = Projector(vol_geom, geom), Projector(vol_geom, geom, max_samples=500)
    torch.testing.assert_close(tiny.forward(x), whole.forward(x))
    torch.testing.assert_close(tiny.adjoint(y), whole.adjoint(y), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(forward_project(x, vol_geom, geom), whole.forward(x))


def test_uncached_multi_block_plan_gives_the_same_operator(monkeypatch):
    """Views planned in several blocks, re-planned on every call, or with kept grids: one operator."""
    from ctgym.ct import projector

    vol_geom = VolumeGeometry((18, 20, 22), 1.0)
    geom = _views(DIRECTIONS)
    g = torch.Generator().manual_seed(7)
    x = torch.rand(vol_geom.shape, generator=g)
    y = torch.rand((geom.n_views, *geom.det_shape), generator=g)
    whole, kept = Projector(vol_geom, geom), Projector(vol_geom, geom, cache_grids=True)
    monkeypatch.setitem(projector._BLOCK_RAYS, "cpu", 2 * 24 * 30)
    monkeypatch.setitem(projector._PLAN_CACHE_BYTES, "cpu", 0)
    blocks = Projector(vol_geom, geom)
    assert blocks._plans is None and len(blocks._blocks) == 4
    for op in (blocks, kept):
        torch.testing.assert_close(op.forward(x), whole.forward(x))
        torch.testing.assert_close(op.adjoint(y), whole.adjoint(y), rtol=1e-5, atol=1e-5)


def test_rays_missing_the_volume_give_zero():
    vol_geom = VolumeGeometry((10, 10, 10), 1.0)
    geom = _ray((-100.0, 30.0, 0.0), (0.0, 30.0, 0.0), n_ray_px=3)
    assert Projector(vol_geom, geom).chunks == []
    assert torch.count_nonzero(forward_project(torch.ones(vol_geom.shape), vol_geom, geom)) == 0
    assert torch.count_nonzero(back_project(torch.ones(1, 3, 3), vol_geom, geom)) == 0


def test_views_are_independent():
    """Projecting a subset of views gives those views of the full projection."""
    vol_geom = VolumeGeometry((18, 20, 22), 1.0)
    geom = _views(DIRECTIONS)
    x = torch.rand(vol_geom.shape, generator=torch.Generator().manual_seed(4))
    full = forward_project(x, vol_geom, geom)
    torch.testing.assert_close(forward_project(x, vol_geom, geom[[1, 4]]), full[[1, 4]])


def test_shapes_dtypes_and_empty_geometry():
    vol_geom = VolumeGeometry((8, 9, 10), 1.0)
    geom = _views(DIRECTIONS[:2], rows=5, cols=7)
    p = forward_project(torch.ones(vol_geom.shape), vol_geom, geom)
    assert p.shape == (2, 5, 7) and p.dtype == torch.float32
    b = back_project(p, vol_geom, geom)
    assert b.shape == (8, 9, 10) and b.dtype == torch.float32
    empty = geom[np.zeros(2, dtype=bool)]
    assert forward_project(torch.ones(vol_geom.shape), vol_geom, empty).shape == (0, 5, 7)
    assert torch.count_nonzero(back_project(torch.zeros(0, 5, 7), vol_geom, empty)) == 0


@pytest.mark.parametrize(
    "volume, match",
    [
        (torch.ones(8, 9, 11), "shape"),
        (torch.ones(8, 9, 10, dtype=torch.float64), "float32"),
        (np.ones((8, 9, 10), dtype=np.float32), "torch.Tensor"),
    ],
)
def test_bad_input_raises_geometry_error(volume, match):
    vol_geom = VolumeGeometry((8, 9, 10), 1.0)
    geom = _views(DIRECTIONS[:2], rows=5, cols=7)
    with pytest.raises(GeometryError, match=match):
        forward_project(volume, vol_geom, geom)
    with pytest.raises(GeometryError, match="shape"):
        back_project(torch.ones(2, 5, 8), vol_geom, geom)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_and_cuda_agree():
    vol_geom = VolumeGeometry((20, 24, 28), (1.1, 0.9, 1.0))
    geom = _views(DIRECTIONS)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(vol_geom.shape, generator=g)
    y = torch.rand((geom.n_views, *geom.det_shape), generator=g)
    fx = forward_project(x.cuda(), vol_geom, geom)
    by = back_project(y.cuda(), vol_geom, geom)
    assert fx.device.type == "cuda" and by.device.type == "cuda"
    torch.testing.assert_close(fx.cpu(), forward_project(x, vol_geom, geom), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(by.cpu(), back_project(y, vol_geom, geom), rtol=1e-4, atol=1e-4)
    assert _adjoint_mismatch_cuda(vol_geom, geom) <= 1e-4


def _adjoint_mismatch_cuda(vol_geom, geom):
    g = torch.Generator(device="cuda").manual_seed(6)
    x = torch.randn(vol_geom.shape, generator=g, device="cuda")
    y = torch.randn((geom.n_views, *geom.det_shape), generator=g, device="cuda")
    lhs = (forward_project(x, vol_geom, geom).double() * y.double()).sum()
    rhs = (x.double() * back_project(y, vol_geom, geom).double()).sum()
    return abs(lhs - rhs).item() / abs(lhs).item()


def test_channels_project_like_single_volumes_and_stay_adjoint():
    """(C, nz, ny, nx) -> (C, V, rows, cols): each channel as alone, and <Ax, y> = <x, A^T y> over channels."""
    vol_geom = VolumeGeometry((20, 24, 28), (1.1, 0.9, 1.0))
    geom = _views(DIRECTIONS)
    op = Projector(vol_geom, geom)
    g = torch.Generator().manual_seed(11)
    x = torch.randn((3, *vol_geom.shape), generator=g)
    y = torch.randn((3, geom.n_views, *geom.det_shape), generator=g)
    ax, aty = op.forward(x), op.adjoint(y)
    assert ax.shape == (3, geom.n_views, *geom.det_shape) and aty.shape == (3, *vol_geom.shape)
    for c in range(3):
        torch.testing.assert_close(ax[c], op.forward(x[c]), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(aty[c], op.adjoint(y[c]), rtol=1e-5, atol=1e-5)
    lhs = (ax.double() * y.double()).sum().item()
    rhs = (x.double() * aty.double()).sum().item()
    assert abs(lhs - rhs) / max(abs(lhs), abs(rhs)) <= 1e-4
    with pytest.raises(GeometryError, match="shape"):
        op.forward(torch.ones(2, 20, 24, 27))
    with pytest.raises(GeometryError, match="shape"):
        op.adjoint(torch.ones(2, geom.n_views, 24, 31))


def test_cached_view_plans_give_the_same_operator():
    """Views planned before (the per-view plan cache) and new ones, mixed: the operator of a fresh plan."""
    from ctgym.ct import projector

    vol_geom = VolumeGeometry((18, 20, 22), 1.0)
    geom = _views(DIRECTIONS)
    g = torch.Generator().manual_seed(12)
    x = torch.rand(vol_geom.shape, generator=g)
    y = torch.rand((geom.n_views, *geom.det_shape), generator=g)
    projector.clear_plan_cache()
    fresh_f, fresh_b = Projector(vol_geom, geom).forward(x), Projector(vol_geom, geom).adjoint(y)
    projector.clear_plan_cache()
    Projector(vol_geom, geom[[0, 2, 5]])  # some views cached, the others planned with them
    assert sum(len(c) for c in projector._VIEW_PLANS.values()) == 3
    mixed = Projector(vol_geom, geom)
    assert sum(len(c) for c in projector._VIEW_PLANS.values()) == geom.n_views
    assert torch.equal(mixed.forward(x), fresh_f)
    assert torch.equal(mixed.adjoint(y), fresh_b)
    projector.clear_plan_cache()


@pytest.mark.parametrize(
    ("vol_geom", "geom"),
    [
        (VolumeGeometry((20, 24, 28), (1.1, 0.9, 1.0)), _views(DIRECTIONS)),
        (VolumeGeometry((17, 16, 9), (1.0, 1.25, 2.5)), _views(DIRECTIONS)),
        (VolumeGeometry((16, 16, 16), 2.0), _views(DIRECTIONS[:4], sod=20.0, sdd=60.0, pixel=3.0)),
    ],
    ids=["non-cubic", "anisotropic", "truncated-rays"],
)
def test_kept_matrix_is_the_same_operator(vol_geom, geom):
    """The sparse matrix holds grid_sample's own weights: forward and adjoint agree with the
    grid path to float32 rounding, channels included, and its transpose is exact."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn((2, *vol_geom.shape), generator=g)
    y = torch.randn((2, geom.n_views, *geom.det_shape), generator=g)
    grid_op, matrix_op = Projector(vol_geom, geom), Projector(vol_geom, geom)
    assert matrix_op.keep_matrix() and matrix_op.matrix_kept and not grid_op.matrix_kept
    for a, b in ((grid_op.forward(x), matrix_op.forward(x)), (grid_op.adjoint(y), matrix_op.adjoint(y))):
        assert a.shape == b.shape and b.dtype == torch.float32
        assert (a - b).abs().max() <= 1e-5 * a.abs().max()
    assert torch.equal(matrix_op.forward(x[0]), matrix_op.forward(x)[0])
    lhs = (matrix_op.forward(x[0]).double() * y[0].double()).sum()
    rhs = (x[0].double() * matrix_op.adjoint(y[0]).double()).sum()
    assert abs(lhs - rhs) <= 1e-6 * abs(lhs)


def test_keep_matrix_respects_its_bound():
    op = Projector(VolumeGeometry((8, 8, 8), 2.0), _views(DIRECTIONS[:2]))
    assert op.keep_matrix(max_bytes=op.matrix_bytes() - 1) is False and not op.matrix_kept
    bound = op.matrix_bytes()
    assert op.keep_matrix(max_bytes=bound) and 0 < op.matrix_bytes() <= bound
