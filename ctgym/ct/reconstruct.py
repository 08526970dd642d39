"""Iterative cone-beam reconstruction: CG on Tikhonov-regularised weighted least squares, and SIRT.

The paper reconstructs with "an iterative conjugate gradient solver run for 30 iterations on a
Tikhonov regularized weighted least squares problem, with the Josephs method": here

    min_x  ||A x - b||_W^2 + lam ||x||^2,      lam = tikhonov * s,

solved by CG on its normal equations ``(A^T W A + lam I) x = A^T W b`` in the CGLS arrangement
(the data residual is carried along, so each iteration costs one forward and one back
projection). ``A`` is :class:`ctgym.ct.projector.Projector` (Joseph's method), ``W`` optional
statistical weights per detector pixel (e.g. the counts), and ``s`` the *mean row sum of*
``A^T W A``, ``1^T A^T W A 1 / n_voxels = (A 1)^T W (A 1) / n_voxels`` -- one forward projection
of a volume of ones. It is a lower bound of the largest eigenvalue of ``A^T W A`` and of the
same order, so ``tikhonov`` is dimensionless and independent of grid, units and number of views.

SIRT (``method="sirt"``) is the classic simultaneous iteration
``x <- x + omega C A^T R (b - A x)`` with ``R = W / A 1`` per ray and ``C = 1 / A^T W`` per
voxel (the plain row and column sums for ``W = 1``), optionally projected onto ``x >= 0``. The
Schur test with ``p = sqrt(W A 1)``, ``q = sqrt(A^T W)`` bounds the spectral radius of
``C A^T R A`` by 1, so it converges for ``0 < omega < 2``; it regularises by early stopping.
Scaling ``W`` changes nothing, and pixels of weight 0 drop out entirely.

Stopping rule (both methods): run ``iterations`` iterations, fewer if the gradient of the
objective vanishes -- CG stops when ``||A^T W r - lam x|| <= tol * ||A^T W b||`` (this includes
a warm start at the solution, which returns ``x0`` after no iteration), SIRT when the update is
exactly zero.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ctgym.ct.projector import Projector
from ctgym.errors import ConfigError, GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["METHODS", "cg", "reconstruct", "sirt", "tikhonov_scale"]

METHODS = ("cg", "sirt")
"""The reconstruction methods :func:`reconstruct` accepts."""

Callback = Callable[[int, torch.Tensor, float], None]

# Kept sampling grids make each projection about 20 % faster on CPU; keep them up to this size.
_GRID_BYTES = {"cpu": 512 << 20, "cuda": 8 << 30}


def _dot(a: torch.Tensor, b: torch.Tensor) -> float:
    """Inner product accumulated in float64."""
    return float(torch.dot(a.reshape(-1).double(), b.reshape(-1).double()))


def _projector(projections, vol_geom, geom, projector: Projector | None) -> Projector:
    if not isinstance(projections, torch.Tensor):
        raise GeometryError(f"projections must be a torch.Tensor, got {type(projections).__name__}")
    if projector is None:
        projector = Projector(vol_geom, geom, projections.device)
        projector.keep_grids(_GRID_BYTES["cuda" if projections.device.type == "cuda" else "cpu"])
    elif projector.vol_geom != vol_geom or projector.geom != geom:
        raise GeometryError("projector was built for another volume or cone-beam geometry")
    projector._check(projections, projector.proj_shape, "projections")
    return projector


def _weights(weights, op: Projector) -> torch.Tensor | None:
    if weights is None:
        return None
    op._check(weights, op.proj_shape, "weights")
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise GeometryError("weights must be finite and >= 0")
    return weights


def _start(x0, op: Projector, device) -> torch.Tensor:
    if x0 is None:
        return torch.zeros(op.vol_geom.shape, dtype=torch.float32, device=device)  # (nz, ny, nx)
    op._check(x0, op.vol_geom.shape, "x0")
    return x0.clone()


def _iterations(iterations) -> int:
    if int(iterations) != iterations or iterations < 0:
        raise ConfigError(f"iterations must be a non-negative integer, got {iterations!r}")
    return int(iterations)


def tikhonov_scale(op: Projector, weights: torch.Tensor | None = None) -> float:
    """The mean row sum of ``A^T W A``: ``(A 1)^T W (A 1) / n_voxels`` (units of ``A`` squared, mm^2)."""
    a1 = op.forward(torch.ones(op.vol_geom.shape, dtype=torch.float32, device=op.device))  # (V, rows, cols)
    wa1 = a1 if weights is None else weights * a1
    return _dot(a1, wa1) / op.vol_geom.n_voxels


def cg(
    projections: torch.Tensor,
    vol_geom: VolumeGeometry,
    geom: ConeBeamGeometry,
    *,
    iterations: int = 30,
    tikhonov: float = 1e-2,
    weights: torch.Tensor | None = None,
    x0: torch.Tensor | None = None,
    callback: Callback | None = None,
    nonneg: bool = False,
    tol: float = 1e-6,
    projector: Projector | None = None,
) -> torch.Tensor:
    """CG (CGLS) on ``min ||A x - b||_W^2 + lam ||x||^2``, ``lam = tikhonov * tikhonov_scale``.

    Args:
        projections: ``(V, rows, cols)`` float32 line integrals ``b``.
        vol_geom, geom: the geometry of ``A``.
        iterations: at most this many iterations (see the module's stopping rule).
        tikhonov: ``lam`` relative to the mean row sum of ``A^T W A`` (>= 0).
        weights: ``(V, rows, cols)`` float32 ``W >= 0``; None for ``W = 1``. A pixel (or view)
            with weight 0 does not influence the result.
        x0: ``(nz, ny, nx)`` float32 warm start; None for zeros.
        callback: called as ``callback(k, x, residual_norm)`` after iteration ``k`` (1-based)
            with ``residual_norm = sqrt(||A x - b||_W^2 + lam ||x||^2)``, the square root of the
            objective, which CG decreases monotonically.
        nonneg: clip the result at 0 after the last iteration (CG itself is unconstrained).
        tol: relative gradient norm at which to stop early.
        projector: a :class:`Projector` of this geometry to reuse.

    Returns:
        ``(nz, ny, nx)`` float32 volume on the projections' device.
    """
    op = _projector(projections, vol_geom, geom, projector)
    n_iter = _iterations(iterations)
    if not tikhonov >= 0:
        raise ConfigError(f"tikhonov must be >= 0, got {tikhonov!r}")
    w = _weights(weights, op)
    x = _start(x0, op, projections.device)
    lam = float(tikhonov) * tikhonov_scale(op, w) if tikhonov > 0 else 0.0

    def weighted(r):
        return r if w is None else w * r

    r = projections - op.forward(x) if x0 is not None else projections.clone()  # (V, rows, cols)
    s = op.adjoint(weighted(r))  # (nz, ny, nx)
    if lam:
        s.sub_(x, alpha=lam)
    gamma = _dot(s, s)
    ref = op.adjoint(weighted(projections)) if x0 is not None else s
    stop = (tol * tol) * _dot(ref, ref)
    p = s.clone()
    for k in range(1, n_iter + 1):
        if gamma <= stop or gamma == 0.0:
            break
        q = op.forward(p)  # (V, rows, cols)
        delta = _dot(q, weighted(q)) + lam * _dot(p, p)
        if delta <= 0.0:
            break
        alpha = gamma / delta
        x.add_(p, alpha=alpha)
        r.sub_(q, alpha=alpha)
        s = op.adjoint(weighted(r))
        if lam:
            s.sub_(x, alpha=lam)
        gamma_new = _dot(s, s)
        p.mul_(gamma_new / gamma).add_(s)
        gamma = gamma_new
        if callback is not None:
            callback(k, x, (_dot(r, weighted(r)) + lam * _dot(x, x)) ** 0.5)
    if nonneg:
        x.clamp_(min=0)
    return x


def sirt(
    projections: torch.Tensor,
    vol_geom: VolumeGeometry,
    geom: ConeBeamGeometry,
    *,
    iterations: int = 30,
    weights: torch.Tensor | None = None,
    x0: torch.Tensor | None = None,
    callback: Callback | None = None,
    nonneg: bool = False,
    relaxation: float = 1.0,
    projector: Projector | None = None,
) -> torch.Tensor:
    """SIRT ``x <- x + omega C A^T R (b - A x)``, optionally projected onto ``x >= 0``.

    ``R = W / A 1`` (per ray), ``C = 1 / A^T W`` (per voxel); rays or voxels with a zero sum
    get 0. The fixed point minimises ``sum_i R_i (A x - b)_i^2``.

    Args:
        projections, vol_geom, geom, weights, x0, projector: as in :func:`cg`.
        iterations: this many iterations (fewer if an update is exactly zero).
        callback: ``callback(k, x, residual_norm)``, ``residual_norm = ||A x_{k-1} - b||_W``,
            the residual of the iterate the update ``k`` was computed from.
        nonneg: project onto ``x >= 0`` after every update.
        relaxation: ``omega`` in ``(0, 2)``.

    Returns:
        ``(nz, ny, nx)`` float32 volume on the projections' device.
    """
    op = _projector(projections, vol_geom, geom, projector)
    n_iter = _iterations(iterations)
    if not 0 < relaxation < 2:
        raise ConfigError(f"relaxation must be in (0, 2), got {relaxation!r}")
    w = _weights(weights, op)
    x = _start(x0, op, projections.device)
    if nonneg:
        x.clamp_(min=0)
    dev = projections.device
    row = op.forward(torch.ones(vol_geom.shape, dtype=torch.float32, device=dev))  # (V, rows, cols)
    r_w = torch.where(row > 0, 1.0 / row.clamp_min(1e-30), torch.zeros_like(row))
    if w is not None:
        r_w = r_w * w
    col = op.adjoint(torch.ones(op.proj_shape, dtype=torch.float32, device=dev) if w is None else w)  # (nz, ny, nx)
    c_w = torch.where(col > 0, relaxation / col.clamp_min(1e-30), torch.zeros_like(col))
    for k in range(1, n_iter + 1):
        res = projections - op.forward(x)  # (V, rows, cols)
        update = op.adjoint(r_w * res) * c_w
        if callback is not None:
            callback(k, x, _dot(res, res if w is None else w * res) ** 0.5)
        if not bool(update.any()):
            break
        x.add_(update)
        if nonneg:
            x.clamp_(min=0)
    return x


def reconstruct(
    projections: torch.Tensor,
    vol_geom: VolumeGeometry,
    geom: ConeBeamGeometry,
    *,
    iterations: int = 30,
    method: str = "cg",
    tikhonov: float = 1e-2,
    weights: torch.Tensor | None = None,
    x0: torch.Tensor | None = None,
    callback: Callback | None = None,
    nonneg: bool = False,
    projector: Projector | None = None,
) -> torch.Tensor:
    """Reconstruct a volume from cone-beam line integrals.

    ``method="cg"``: :func:`cg` (the paper's solver, Tikhonov-regularised WLS);
    ``method="sirt"``: :func:`sirt` (``tikhonov`` is not used; it regularises by early
    stopping). See the module docstring for the stopping rule.

    Args:
        projections: ``(V, rows, cols)`` float32 ``-log(I / I0)``.
        vol_geom: grid of the result.
        geom: the ``V`` views.
        iterations, tikhonov, weights, x0, callback, nonneg, projector: see :func:`cg` / :func:`sirt`.

    Returns:
        ``(nz, ny, nx)`` float32 tensor on the projections' device.
    """
    if method == "cg":
        return cg(projections, vol_geom, geom, iterations=iterations, tikhonov=tikhonov, weights=weights, x0=x0,
                  callback=callback, nonneg=nonneg, projector=projector)
    if method == "sirt":
        return sirt(projections, vol_geom, geom, iterations=iterations, weights=weights, x0=x0, callback=callback,
                    nonneg=nonneg, projector=projector)
    raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
