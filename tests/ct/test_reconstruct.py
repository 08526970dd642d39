"""Reconstruction: CG on Tikhonov-regularised WLS and SIRT, on a small phantom from spread views."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctgym.ct.projector import Projector, back_project, forward_project
from ctgym.ct.reconstruct import IncrementalCG, cg, reconstruct, sirt, tikhonov_scale
from ctgym.errors import ConfigError, GeometryError
from ctgym.geometry import ScannerSetup, VolumeGeometry, rotation_from_direction

VOL = VolumeGeometry.cube(32, 100.0)


def _spread_geometry(n_views: int):
    """``n_views`` directions on a Fibonacci sphere, the fast config's distances, 40x40 pixels of 10.8 mm."""
    k = np.arange(n_views) + 0.5
    z = 1 - 2 * k / n_views
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
    rots = np.stack([rotation_from_direction(d, 0.7 * i) for i, d in enumerate(dirs)])
    return ScannerSetup(300.0, 1200.0, 40, 40, 10.8).geometry(rots, np.zeros(3))


GEOM = _spread_geometry(60)


def _phantom() -> torch.Tensor:
    """Two balls and a cube of different attenuation (1/mm), ``(32, 32, 32)``."""
    c = VOL.centres_mm()
    vol = np.zeros(VOL.shape, dtype=np.float32)
    vol[((c - [15.0, -10.0, 5.0]) ** 2).sum(-1) < 15.0**2] = 0.02
    vol[(np.abs(c - [-15.0, 15.0, -10.0]) < 10.0).all(-1)] = 0.05
    vol[((c - [-5.0, -20.0, 20.0]) ** 2).sum(-1) < 8.0**2] = 0.03
    return torch.as_tensor(vol)


@pytest.fixture(scope="module")
def problem():
    truth = _phantom()
    op = Projector(VOL, GEOM)
    op.keep_grids()
    return truth, op.forward(truth), op


def _rel(a, b):
    return (torch.linalg.vector_norm(a - b) / torch.linalg.vector_norm(b)).item()


def _objective(op, x, b, lam, w=None):
    r = op.forward(x) - b
    wr = r if w is None else w * r
    return float((r.double() * wr.double()).sum() + lam * (x.double() ** 2).sum())


def test_cg_reconstructs_the_phantom_with_a_monotone_objective(problem):
    truth, b, op = problem
    seen = []
    x = reconstruct(
        b, VOL, GEOM, iterations=30, tikhonov=0.0, projector=op, callback=lambda k, x, res: seen.append((k, res))
    )
    assert _rel(x, truth) < 0.05
    ks, res = zip(*seen, strict=True)
    assert list(ks) == list(range(1, 31))
    assert np.all(np.diff(res) <= 1e-6 * res[0]), "CG must decrease the objective monotonically"
    assert res[-1] < 0.01 * res[0]
    # The reported residual is the square root of the objective at the returned x.
    assert res[-1] == pytest.approx(_objective(op, x, b, 0.0) ** 0.5, rel=1e-3)


def test_cg_solves_the_tikhonov_normal_equations(problem):
    """With lam > 0 the result satisfies (A^T A + lam I) x = A^T b, lam = tikhonov * mean row sum."""
    _, b, op = problem
    tik = 1e-2
    seen = []
    x = cg(
        b, VOL, GEOM, iterations=40, tikhonov=tik, tol=0.0, projector=op, callback=lambda k, x, res: seen.append(res)
    )
    lam = tik * tikhonov_scale(op)
    normal = op.adjoint(b)
    grad = normal - op.adjoint(op.forward(x)) - lam * x
    assert torch.linalg.vector_norm(grad) < 1e-3 * torch.linalg.vector_norm(normal)
    # ... and not those of the unregularised problem: lam matters.
    assert torch.linalg.vector_norm(grad + lam * x) > 1e-2 * torch.linalg.vector_norm(normal)
    assert np.all(np.diff(seen) <= 1e-6 * seen[0])
    assert seen[-1] == pytest.approx(_objective(op, x, b, lam) ** 0.5, rel=1e-3)


def test_tikhonov_scale_is_the_mean_row_sum_of_the_normal_operator(problem):
    _, _, op = problem
    ones = torch.ones(VOL.shape)
    mean_row_sum = op.adjoint(op.forward(ones)).double().mean().item()
    assert tikhonov_scale(op) == pytest.approx(mean_row_sum, rel=1e-4)
    w = torch.rand(op.proj_shape, generator=torch.Generator().manual_seed(0))
    assert tikhonov_scale(op, w) == pytest.approx(op.adjoint(w * op.forward(ones)).double().mean().item(), rel=1e-4)


def test_warm_start_at_the_solution_stays_there(problem):
    _, b, op = problem
    x_star = cg(b, VOL, GEOM, iterations=200, tikhonov=1e-2, tol=1e-6, projector=op)
    again = cg(b, VOL, GEOM, iterations=10, tikhonov=1e-2, x0=x_star, projector=op)
    assert _rel(again, x_star) < 1e-3
    # A warm start from a partial solution keeps improving it.
    part = cg(b, VOL, GEOM, iterations=3, tikhonov=1e-2, projector=op)
    more = cg(b, VOL, GEOM, iterations=3, tikhonov=1e-2, x0=part, projector=op)
    lam = 1e-2 * tikhonov_scale(op)
    assert _objective(op, more, b, lam) < _objective(op, part, b, lam)
    assert _rel(more, x_star) < _rel(part, x_star)


def test_sirt_converges_and_respects_nonnegativity(problem):
    truth, b, op = problem
    seen, errors = [], []

    def watch(k, x, res):
        seen.append(res)
        errors.append(_rel(x, truth))

    x = sirt(b, VOL, GEOM, iterations=30, relaxation=1.9, projector=op, callback=watch)
    assert np.all(np.diff(seen) <= 0)
    assert seen[-1] < 0.1 * seen[0]
    err = _rel(x, truth)
    assert err < 0.25 and err < 0.5 * errors[5]
    xp = sirt(b, VOL, GEOM, iterations=30, relaxation=1.9, nonneg=True, projector=op)
    assert float(xp.min()) >= 0.0
    assert _rel(xp, truth) < err, "the non-negativity constraint holds for the phantom, so it must help"


@pytest.mark.parametrize("method", ["cg", "sirt"])
def test_a_view_with_weight_zero_is_ignored(problem, method):
    """Corrupt one view and give it weight 0: the result is that of the other views alone."""
    _, b, op = problem
    bad = b.clone()
    bad[7] += 5.0 * torch.rand(bad[7].shape, generator=torch.Generator().manual_seed(1))
    w = torch.ones_like(b)
    w[7] = 0.0
    keep = np.arange(GEOM.n_views) != 7
    x_w = reconstruct(bad, VOL, GEOM, iterations=10, method=method, weights=w, projector=op)
    x_sub = reconstruct(b[torch.as_tensor(keep)].contiguous(), VOL, GEOM[keep], iterations=10, method=method)
    torch.testing.assert_close(x_w, x_sub, rtol=1e-3, atol=1e-4 * float(x_sub.abs().max()))
    # Without the weights the corruption shows.
    x_bad = reconstruct(bad, VOL, GEOM, iterations=10, method=method, projector=op)
    assert _rel(x_bad, x_sub) > 10 * _rel(x_w, x_sub)


def test_weights_enter_as_relative_weights(problem):
    """Scaling all weights changes nothing (tikhonov is relative); reweighting pixels changes the result."""
    _, b, op = problem
    noisy = b + 0.05 * torch.randn(b.shape, generator=torch.Generator().manual_seed(2))
    w = 0.5 + torch.rand(b.shape, generator=torch.Generator().manual_seed(3))
    x1 = reconstruct(noisy, VOL, GEOM, iterations=8, weights=w, projector=op)
    x3 = reconstruct(noisy, VOL, GEOM, iterations=8, weights=3.0 * w, projector=op)
    torch.testing.assert_close(x3, x1, rtol=1e-3, atol=1e-4 * float(x1.abs().max()))
    x_u = reconstruct(noisy, VOL, GEOM, iterations=8, projector=op)
    assert _rel(x_u, x1) > 1e-2


def test_result_is_on_the_input_device_and_float32(problem):
    _, b, op = problem
    x = reconstruct(b, VOL, GEOM, iterations=2, projector=op)
    assert x.dtype == torch.float32 and x.device == b.device and x.shape == VOL.shape


def test_bad_arguments_raise_clear_errors(problem):
    _, b, op = problem
    with pytest.raises(ConfigError, match="cg, sirt"):
        reconstruct(b, VOL, GEOM, method="fbp")
    with pytest.raises(ConfigError, match="iterations"):
        reconstruct(b, VOL, GEOM, iterations=-1, projector=op)
    with pytest.raises(ConfigError, match="tikhonov"):
        reconstruct(b, VOL, GEOM, tikhonov=-1.0, projector=op)
    with pytest.raises(GeometryError, match=">= 0"):
        reconstruct(b, VOL, GEOM, weights=-torch.ones_like(b), projector=op)
    with pytest.raises(GeometryError, match="shape"):
        reconstruct(b[:5], VOL, GEOM, projector=op)
    with pytest.raises(GeometryError, match="another"):
        reconstruct(b[:5], VOL, GEOM[:5], projector=op)
    with pytest.raises(ConfigError, match="relaxation"):
        sirt(b, VOL, GEOM, relaxation=2.0, projector=op)
    with pytest.raises(GeometryError, match="float32"):
        reconstruct(b, VOL, GEOM, x0=torch.zeros(VOL.shape, dtype=torch.float64), projector=op)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("method", ["cg", "sirt"])
def test_cpu_and_cuda_reconstructions_agree(problem, method):
    _, b, _ = problem
    x_cpu = reconstruct(b, VOL, GEOM, iterations=10, method=method)
    x_gpu = reconstruct(b.cuda(), VOL, GEOM, iterations=10, method=method)
    assert x_gpu.device.type == "cuda"
    torch.testing.assert_close(x_gpu.cpu(), x_cpu, rtol=1e-3, atol=1e-3 * float(x_cpu.abs().max()))
    # The pair on the GPU is adjoint too.
    y = torch.rand(b.shape, device="cuda")
    xr = torch.rand(VOL.shape, device="cuda")
    lhs = (forward_project(xr, VOL, GEOM).double() * y.double()).sum()
    rhs = (xr.double() * back_project(y, VOL, GEOM).double()).sum()
    assert abs(lhs - rhs).item() <= 1e-4 * abs(lhs).item()


def test_incremental_cg_matches_warm_started_cg_on_the_growing_view_set(problem):
    """Views added one at a time, a few iterations each (the acquisition loop): the carried
    residual, gradient, lam and stopping reference give what a fresh warm-started ``cg`` on all
    views so far gives, while groups of views are merged and sealed along the way."""
    _, b, _ = problem
    w = torch.linspace(0.5, 1.5, b.numel()).reshape(b.shape)
    state = IncrementalCG(VOL, tikhonov=1e-2, group_views=4)
    state.add_views(b[:40], GEOM[:40], w[:40])
    x_ref = cg(b[:40], VOL, GEOM[:40], iterations=5, tikhonov=1e-2, weights=w[:40])
    assert _rel(state.solve(5).clone(), x_ref) < 1e-5
    for n in range(41, 50):
        state.add_views(b[n - 1 : n], GEOM[n - 1 : n], w[n - 1 : n])
        x_ref = cg(b[:n], VOL, GEOM[:n], iterations=2, tikhonov=1e-2, weights=w[:n], x0=x_ref)
        assert _rel(state.solve(2).clone(), x_ref) < 1e-4, n
    assert state.n_views == 49
    assert state.lam == pytest.approx(1e-2 * tikhonov_scale(Projector(VOL, GEOM[:49]), w[:49]), rel=1e-5)


def test_incremental_cg_refuses_an_empty_solve_and_mismatched_views(problem):
    _, b, _ = problem
    state = IncrementalCG(VOL)
    with pytest.raises(GeometryError, match="add_views"):
        state.solve(3)
    with pytest.raises(GeometryError, match="shape"):
        state.add_views(b[:2, :10], GEOM[:2])
    with pytest.raises(ConfigError, match="group_views"):
        IncrementalCG(VOL, group_views=0)


def test_incremental_cg_groups_share_one_grid_memory_bound(problem, monkeypatch):
    """Kept sampling grids are bounded over all groups together, not per group (at the paper's
    scale one bound per group of 16 views would add up to hundreds of GB), and the result does
    not depend on which groups keep them."""
    import importlib

    rec = importlib.import_module("ctgym.ct.reconstruct")  # the package re-exports a function of that name
    _, b, _ = problem
    one_view = Projector(VOL, GEOM[:1]).grid_bytes()
    monkeypatch.setitem(rec._GRID_BYTES, "cpu", int(8.5 * one_view))  # room for about 8 views' grids
    monkeypatch.setattr(rec, "_MATRIX_BYTES", 0)  # full groups would keep matrices instead
    state = IncrementalCG(VOL, tikhonov=1e-2, group_views=4)
    for n in range(20):
        state.add_views(b[n : n + 1], GEOM[n : n + 1])
    kept = [g.op.grid_bytes() for g in state._groups if g.op.grids_kept]
    assert 0 < sum(kept) <= 8.5 * one_view * 1.2 and len(kept) < len(state._groups)
    x = state.solve(4).clone()
    assert _rel(x, cg(b[:20], VOL, GEOM[:20], iterations=4, tikhonov=1e-2)) < 1e-4


def test_incremental_cg_full_groups_keep_matrices_within_one_bound(problem, monkeypatch):
    """Full groups apply A as a sparse matrix, the matrices of all groups within one bound, and
    the result is the same as with sampling grids (and as one-shot CG)."""
    import importlib

    rec = importlib.import_module("ctgym.ct.reconstruct")
    _, b, _ = problem
    four_views = Projector(VOL, GEOM[:4]).matrix_bytes()
    monkeypatch.setattr(rec, "_MATRIX_BYTES", int(2.5 * four_views))  # room for two full groups
    state = IncrementalCG(VOL, tikhonov=1e-2, group_views=4)
    for n in range(18):
        state.add_views(b[n : n + 1], GEOM[n : n + 1])
    kept = [g.op.matrix_kept for g in state._groups]
    assert kept[:2] == [True, True] and not any(kept[2:]), kept
    x = state.solve(4).clone()
    assert _rel(x, cg(b[:18], VOL, GEOM[:18], iterations=4, tikhonov=1e-2)) < 1e-4


@pytest.mark.parametrize("matrices", [True, False], ids=["matrices", "grids"])
def test_incremental_cg_state_restores_the_solver_exactly(problem, matrices):
    """A solver rebuilt from its state() continues exactly as the original does."""
    _, b, _ = problem
    kwargs = {"tikhonov": 1e-2, "group_views": 4, "keep_matrices": matrices}
    original = IncrementalCG(VOL, **kwargs)
    for n in range(10):
        original.add_views(b[n : n + 1], GEOM[n : n + 1])
    original.solve(3)
    restored = IncrementalCG.from_state(original.state(), VOL, "cpu", **kwargs)
    assert [g.op.matrix_kept for g in restored._groups] == [g.op.matrix_kept for g in original._groups]
    for state in (original, restored):
        state.add_views(b[10:11], GEOM[10:11])
    assert torch.equal(restored.solve(2), original.solve(2))
