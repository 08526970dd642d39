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

**Choosing the weight.** Each configuration fixes one weight, ``recon.tikhonov`` in its YAML,
tuned once on procedural samples and never on the paper's samples, which are test samples: of
the weights 1e-2, 1e-3 and 1e-4, the one whose final-grid reconstructions from the config's
budget of random views, simulated with the config's physics and noise, score the best headline
``quality`` of ``ctgym.metrics`` (``scripts/bench_recon_floor.py``). The loop's warm-started
updates use the same weight.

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
from dataclasses import dataclass

import torch

from ctgym.ct.projector import Projector
from ctgym.errors import ConfigError, GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["METHODS", "IncrementalCG", "cg", "reconstruct", "sirt", "tikhonov_scale"]

METHODS = ("cg", "sirt")
"""The reconstruction methods :func:`reconstruct` accepts."""

Callback = Callable[[int, torch.Tensor, float], None]

# Kept sampling grids make each projection about 20 % faster on CPU; keep them up to this size.
_GRID_BYTES = {"cpu": 512 << 20, "cuda": 8 << 30}
# A full group of IncrementalCG keeps A as a sparse matrix on the CPU (forward and adjoint about
# 2 and 5 times faster than with grids, building it costs about 14 ms a 32 x 32 view), up to this size.
_MATRIX_BYTES = 768 << 20


def _dot(a: torch.Tensor, b: torch.Tensor) -> float:
    """Inner product accumulated in float64."""
    return float(torch.dot(a.reshape(-1).double(), b.reshape(-1).double()))


def _projector(
    projections, vol_geom, geom, projector: Projector | None, check: bool = True, keep: int | None = None
) -> Projector:
    """``projector``, checked, or a new one that keeps its grids if they fit ``keep`` bytes
    (default ``_GRID_BYTES``; 0 or False: never)."""
    if not isinstance(projections, torch.Tensor):
        raise GeometryError(f"projections must be a torch.Tensor, got {type(projections).__name__}")
    if projector is None:
        projector = Projector(vol_geom, geom, projections.device)
        budget = _GRID_BYTES["cuda" if projections.device.type == "cuda" else "cpu"] if keep is None else int(keep)
        if budget > 0:
            projector.keep_grids(budget)
    elif projector.vol_geom != vol_geom or projector.geom != geom:
        raise GeometryError("projector was built for another volume or cone-beam geometry")
    if check:
        projector.check_tensor(projections, projector.proj_shape, "projections")
    return projector


def _weights(weights, op: Projector) -> torch.Tensor | None:
    if weights is None:
        return None
    op.check_tensor(weights, op.proj_shape, "weights")
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise GeometryError("weights must be finite and >= 0")
    return weights


def _start(x0, op: Projector, device) -> torch.Tensor:
    if x0 is None:
        return torch.zeros(op.vol_geom.shape, dtype=torch.float32, device=device)  # (nz, ny, nx)
    op.check_tensor(x0, op.vol_geom.shape, "x0")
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


class IncrementalCG:
    """CGLS on ``min ||A x - b||_W^2 + lam ||x||^2`` over a set of views that grows.

    The acquisition loop adds one view at a time and runs a few warm-started CG iterations
    after each. A fresh :func:`cg` call would project every view four more times per update
    just to set up (the start residual ``b - A x0``, its back projection, ``A 1`` for
    ``lam`` and ``A^T W b`` for the stopping rule); this object carries those along instead
    -- the residual ``r = b - A x`` per view, ``g = A^T W r``, ``A^T W b`` and the terms of
    ``tikhonov_scale`` -- so :meth:`add_views` projects only the new views, and each
    :meth:`solve` iteration costs one forward and one back projection of all views, as in
    :func:`cg`. Each :meth:`solve` restarts CG from the current ``x`` (``lam`` changes as views
    arrive), which is exactly what ``cg(..., x0=x)`` on all views does; only float32 rounding
    of the carried residual differs.

    Views are kept in groups of at most ``group_views`` (each with its own :class:`Projector`
    and, within the memory bound, kept sampling grids), so adding a view re-plans one small
    group, not the whole set. On the CPU a full group keeps its ``A`` as a sparse matrix
    (:meth:`Projector.keep_matrix`, within ``_MATRIX_BYTES``), which the iterations then apply.

    Args:
        vol_geom: the grid of ``x``.
        device: torch device of the state; inputs must be on it.
        tikhonov: ``lam`` relative to the mean row sum of ``A^T W A`` (>= 0).
        x0: ``(nz, ny, nx)`` float32 start (copied); None for zeros.
        group_views: views per group.
        keep_matrices: let full groups keep sparse matrices on the CPU (worth it when the views
            are iterated over again and again, as in the acquisition loop).
    """

    def __init__(
        self,
        vol_geom: VolumeGeometry,
        device: torch.device | str = "cpu",
        *,
        tikhonov: float = 1e-2,
        x0: torch.Tensor | None = None,
        group_views: int = 16,
        keep_matrices: bool = True,
    ):
        if not tikhonov >= 0:
            raise ConfigError(f"tikhonov must be >= 0, got {tikhonov!r}")
        if int(group_views) != group_views or group_views < 1:
            raise ConfigError(f"group_views must be a positive integer, got {group_views!r}")
        self.vol_geom = vol_geom
        self.device = torch.device(device)
        self.tikhonov = float(tikhonov)
        self.group_views = int(group_views)
        self.keep_matrices = bool(keep_matrices) and self.device.type == "cpu"
        self._groups: list[_Group] = []
        self._zero_start = x0 is None
        if x0 is None:
            self.x = torch.zeros(vol_geom.shape, dtype=torch.float32, device=self.device)  # (nz, ny, nx)
        else:
            if (
                not isinstance(x0, torch.Tensor)
                or tuple(x0.shape) != tuple(vol_geom.shape)
                or x0.dtype != torch.float32
            ):
                raise GeometryError(f"x0 must be a float32 tensor of shape {tuple(vol_geom.shape)}")
            self.x = x0.to(self.device).clone()
        self._g = torch.zeros_like(self.x)  # A^T W r
        self._ref = torch.zeros_like(self.x)  # A^T W b
        self._scale_sum = 0.0  # (A 1)^T W (A 1)

    @property
    def n_views(self) -> int:
        return sum(grp.op.geom.n_views for grp in self._groups)

    @property
    def lam(self) -> float:
        """``tikhonov * tikhonov_scale`` of the views so far."""
        return self.tikhonov * self._scale_sum / self.vol_geom.n_voxels if self.tikhonov > 0 else 0.0

    def add_views(
        self,
        projections: torch.Tensor,
        geom: ConeBeamGeometry,
        weights: torch.Tensor | None = None,
        projector: Projector | None = None,
    ) -> None:
        """Add ``V`` views: ``projections`` ``(V, rows, cols)`` float32, their ``geom`` and ``W``.

        ``projector``: a :class:`Projector` of exactly these views to use (it then forms a group
        of its own). Costs one forward and one back projection of the new views, of two channels
        each (one when ``x`` is still the zero start or, forward, without Tikhonov).
        """
        last = self._groups[-1] if self._groups else None
        merge = (
            projector is None
            and last is not None
            and not last.sealed
            and last.op.geom.det_shape == geom.det_shape
            and last.op.geom.n_views + geom.n_views <= self.group_views
        )
        if projector is not None:
            op_new = _projector(projections, self.vol_geom, geom, projector)
        else:  # a view about to join the open group plans its rays but keeps no grids, nor does a full group
            keep = not (merge or self._takes_matrix(geom.n_views)) and self._grid_budget()
            op_new = _projector(projections, self.vol_geom, geom, None, keep=keep)
        if op_new.device != self.device:
            raise GeometryError(f"projections are on {op_new.device}, the reconstruction on {self.device}")
        w = _weights(weights, op_new)
        # One pass each way, the volumes or images as channels: A [1, x] and A^T W [b, r].
        vols = ([torch.ones_like(self.x)] if self.tikhonov > 0 else []) + ([] if self._zero_start else [self.x])
        fwd = op_new.forward(torch.stack(vols)) if vols else None  # (C, V, rows, cols)
        if self.tikhonov > 0:
            a1 = fwd[0]
            self._scale_sum += _dot(a1, a1 if w is None else w * a1)
        r = projections.clone() if self._zero_start else projections - fwd[-1]
        images = [projections] + ([] if self._zero_start else [r])  # at the zero start r = b
        back = op_new.adjoint(torch.stack(images) if w is None else w * torch.stack(images))  # (C, nz, ny, nx)
        self._ref += back[0]
        self._g += back[-1]
        if merge:
            self._groups.pop()
            merged = ConeBeamGeometry.concatenate([last.op.geom, geom])
            w_all = (
                None
                if (last.w is None and w is None)
                else torch.cat(
                    [
                        last.w if last.w is not None else torch.ones_like(last.r),
                        w if w is not None else torch.ones_like(r),
                    ]
                )
            )
            keep = not self._takes_matrix(merged.n_views) and self._grid_budget()
            op = _projector(projections, self.vol_geom, merged, None, check=False, keep=keep)
            self._groups.append(_Group(op, torch.cat([last.r, r]), w_all, sealed=False))
        else:
            self._groups.append(_Group(op_new, r, w, sealed=projector is not None or geom.n_views >= self.group_views))
        self._keep_matrix(self._groups[-1])

    def _takes_matrix(self, n_views: int) -> bool:
        """Whether a group of ``n_views`` views is full and so tries to keep a sparse matrix (it
        takes no more views: worth the set-up) rather than sampling grids."""
        return self.keep_matrices and n_views >= self.group_views

    def _keep_matrix(self, grp: _Group) -> None:
        """A full group keeps its sparse matrix within the matrices' bound, else its sampling
        grids within theirs."""
        if self._takes_matrix(grp.op.geom.n_views) and not grp.op.keep_matrix(self._matrix_budget()):
            grp.op.keep_grids(self._grid_budget())

    def _matrix_budget(self) -> int:
        """Bytes of sparse matrices a full group may still keep: all groups share one bound."""
        return max(0, _MATRIX_BYTES - sum(grp.op.matrix_bytes() for grp in self._groups if grp.op.matrix_kept))

    def _grid_budget(self) -> int:
        """Bytes of sampling grids a new group may still keep: all groups share one bound."""
        kept = sum(grp.op.grid_bytes() for grp in self._groups if grp.op.grids_kept)
        return max(0, _GRID_BYTES["cuda" if self.device.type == "cuda" else "cpu"] - kept)

    def state(self) -> dict:
        """The solver's state without its projectors: tensors (cloned), the groups' geometries and
        scalars, for :meth:`from_state` (a snapshot to store or to restore many times)."""
        return {
            "x": self.x.clone(),
            "g": self._g.clone(),
            "ref": self._ref.clone(),
            "scale_sum": self._scale_sum,
            "zero_start": self._zero_start,
            "groups": [(grp.op.geom, grp.r.clone(), grp.w, grp.sealed) for grp in self._groups],
        }

    @classmethod
    def from_state(
        cls, state: dict, vol_geom: VolumeGeometry, device, *, projectors: list[Projector] | None = None, **kwargs
    ) -> IncrementalCG:
        """The solver of a :meth:`state` snapshot (``kwargs`` as the constructor's: ``tikhonov``,
        ``group_views``, ``keep_matrices``). Continues exactly where the snapshot's solver was.

        ``projectors``: the groups' projectors of an earlier restore of the same snapshot
        (:meth:`projectors`), shared, not copied (a group's projector is never changed once
        built); without, they are planned anew, their matrices built within the bounds."""
        out = cls(vol_geom, device, **kwargs)
        out.x, out._g, out._ref = (state[k].to(out.device).clone() for k in ("x", "g", "ref"))
        out._scale_sum = float(state["scale_sum"])
        out._zero_start = bool(state["zero_start"])
        if projectors is not None and len(projectors) != len(state["groups"]):
            raise GeometryError(f"{len(projectors)} projectors for a state of {len(state['groups'])} groups")
        for i, (geom, r, w, sealed) in enumerate(state["groups"]):
            r = r.to(out.device).clone()
            if projectors is not None:
                out._groups.append(_Group(projectors[i], r, None if w is None else w.to(out.device), sealed))
                continue
            keep = not out._takes_matrix(geom.n_views) and out._grid_budget()
            op = _projector(r, vol_geom, geom, None, check=False, keep=keep)
            out._groups.append(_Group(op, r, None if w is None else w.to(out.device), sealed))
            out._keep_matrix(out._groups[-1])
        return out

    def projectors(self) -> list[Projector]:
        """The groups' projectors, in order (for :meth:`from_state` of the same snapshot)."""
        return [grp.op for grp in self._groups]

    def project(self, volume: torch.Tensor) -> torch.Tensor:
        """``A volume`` over every view so far, in the order added, by the groups' projectors
        (their kept matrices or grids: nothing is planned again): ``(nz, ny, nx)`` ->
        ``(V, rows, cols)`` float32."""
        if not self._groups:
            raise GeometryError("no views to project: add_views first")
        return torch.cat([grp.op.forward(volume) for grp in self._groups])

    def solve(self, iterations: int, *, tol: float = 1e-6, callback: Callback | None = None) -> torch.Tensor:
        """Run at most ``iterations`` CG iterations from the current ``x``; returns the live ``x``.

        The stopping rule and ``callback`` are those of :func:`cg`.
        """
        n_iter = _iterations(iterations)
        if not self._groups:
            raise GeometryError("no views to reconstruct from: add_views first")
        lam = self.lam
        x = self.x
        s = self._g - lam * x if lam else self._g.clone()
        gamma = _dot(s, s)
        stop = (tol * tol) * _dot(self._ref, self._ref) if tol > 0 else 0.0
        p = s.clone()
        for k in range(1, n_iter + 1):
            if gamma <= stop or gamma == 0.0:
                break
            qs = [grp.op.forward(p) for grp in self._groups]  # (V_g, rows, cols) each
            delta = sum(_dot(q, grp.weighted(q)) for q, grp in zip(qs, self._groups, strict=True)) + lam * _dot(p, p)
            if delta <= 0.0:
                break
            alpha = gamma / delta
            x.add_(p, alpha=alpha)
            g = torch.zeros_like(x)
            for q, grp in zip(qs, self._groups, strict=True):
                grp.r.sub_(q, alpha=alpha)
                g += grp.op.adjoint(grp.weighted(grp.r))
            self._g = g
            s = g - lam * x if lam else g.clone()
            gamma_new = _dot(s, s)
            p.mul_(gamma_new / gamma).add_(s)
            gamma = gamma_new
            if callback is not None:
                data = sum(_dot(grp.r, grp.weighted(grp.r)) for grp in self._groups)
                callback(k, x, (data + lam * _dot(x, x)) ** 0.5)
        self._zero_start = self._zero_start and not bool(x.any())
        return x


@dataclass
class _Group:
    """Views of an :class:`IncrementalCG` that share one projector."""

    op: Projector
    r: torch.Tensor  # (V_g, rows, cols) residual b - A x
    w: torch.Tensor | None  # (V_g, rows, cols) weights, None for 1
    sealed: bool  # takes no more views

    def weighted(self, y: torch.Tensor) -> torch.Tensor:
        return y if self.w is None else self.w * y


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

    One :class:`IncrementalCG` with all views at once.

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
            objective, which CG decreases monotonically. ``x`` is the live iterate; clone it to
            keep it.
        nonneg: clip the result at 0 after the last iteration (CG itself is unconstrained).
        tol: relative gradient norm at which to stop early.
        projector: a :class:`Projector` of this geometry to reuse.

    Returns:
        ``(nz, ny, nx)`` float32 volume on the projections' device.
    """
    op = _projector(projections, vol_geom, geom, projector)
    if x0 is not None:
        op.check_tensor(x0, op.vol_geom.shape, "x0")
    state = IncrementalCG(
        vol_geom, projections.device, tikhonov=tikhonov, x0=x0, group_views=geom.n_views, keep_matrices=False
    )
    state.add_views(projections, geom, weights, projector=op)
    x = state.solve(iterations, tol=tol, callback=callback)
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
        callback: called as ``callback(k, x, residual_norm)`` after update ``k`` (1-based) with
            ``residual_norm = ||A x_{k-1} - b||_W``, the residual the update was computed from
            (known without an extra projection). ``x`` is the live iterate; clone it to keep it.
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
        if not bool(update.any()):
            break
        x.add_(update)
        if nonneg:
            x.clamp_(min=0)
        if callback is not None:
            callback(k, x, _dot(res, res if w is None else w * res) ** 0.5)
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
        return cg(
            projections,
            vol_geom,
            geom,
            iterations=iterations,
            tikhonov=tikhonov,
            weights=weights,
            x0=x0,
            callback=callback,
            nonneg=nonneg,
            projector=projector,
        )
    if method == "sirt":
        return sirt(
            projections,
            vol_geom,
            geom,
            iterations=iterations,
            weights=weights,
            x0=x0,
            callback=callback,
            nonneg=nonneg,
            projector=projector,
        )
    raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
