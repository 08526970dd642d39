"""The matched cone-beam projector pair: Joseph's method as batched 2D bilinear interpolation.

Discretisation (one operator ``A``, used by both functions):

* Every ray runs from the source ``src`` to the centre of its detector pixel,
  ``det + (c - (cols-1)/2) u + (r - (rows-1)/2) v`` (ASTRA ``cone_vec``, sample frame, mm).
* Each ray picks its own *dominant axis* ``a`` -- the volume axis along which it advances most
  in voxel units, ``argmax |d_a| / delta_a`` (Joseph). The volume is cut into the slices
  perpendicular to ``a`` (``n_a`` of them, at the voxel centres); the ray meets slice ``k`` at
  one point, where the slice is interpolated bilinearly, with the volume taken as zero outside
  (a voxel's value falls off linearly to zero one voxel beyond the outermost centres).
* The line integral is ``sum_k f(p_k) * delta_a * |d| / |d_a|``: sample times the ray's length
  between two slice planes. A volume of ones thus gives chord lengths in mm, and attenuation in
  1/mm gives dimensionless line integrals.
* Only the part of the line between source and pixel counts: slices beyond either end are left
  out (this only matters when the source or detector lies inside the volume's slab).

All rays with the same dominant axis are processed together: the volume is permuted once so
that its slices along ``a`` are the batch dimension of ``torch.nn.functional.grid_sample``, and
the sampling grid holds, for every slice, the in-slice point of every ray of a chunk. The
adjoint ``back_project`` runs the transpose of exactly that computation (PyTorch's
``grid_sampler_2d_backward``, which scatters with the same bilinear weights), so
``<A x, y> = <x, A^T y>`` up to float32 rounding. CPU and CUDA run the same code; memory is
bounded by processing rays in chunks of at most ``max_samples`` (slice, ray) points.

``Projector`` holds the per-ray set-up of one geometry for reuse (e.g. across CG iterations);
``forward_project`` and ``back_project`` are the public one-shot functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["Projector", "back_project", "default_max_samples", "forward_project"]

# Dominant axis a (index into (x, y, z)) -> (permutation of the (z, y, x) volume into
# (n_a, H, W), xyz index of the H axis, xyz index of the W axis).
_AXIS_LAYOUT = {
    2: ((0, 1, 2), 1, 0),  # z slices: (nz, ny, nx), H = y, W = x
    1: ((1, 0, 2), 2, 0),  # y slices: (ny, nz, nx), H = z, W = x
    0: ((2, 0, 1), 2, 1),  # x slices: (nx, nz, ny), H = z, W = y
}
# Inverse permutations, (n_a, H, W) -> (z, y, x).
_AXIS_UNPERMUTE = {a: tuple(int(i) for i in np.argsort(p)) for a, (p, _, _) in _AXIS_LAYOUT.items()}
# The xyz axis index -> its index in the (z, y, x) shape / voxel_size tuples.
_ZYX = {0: 2, 1: 1, 2: 0}
# A normalised grid coordinate far outside [-1, 1]: sampling there gives exactly zero.
_OUTSIDE = 4.0


def default_max_samples(device: torch.device | str) -> int:
    """Default bound on (slice, ray) sample points per chunk: 2^22 on CPU, 2^26 on CUDA.

    A chunk holds its sampling grid (8 bytes a point) and the samples (4 bytes a point), so
    the bounds are about 50 MB and 800 MB of working memory.
    """
    return 1 << 26 if torch.device(device).type == "cuda" else 1 << 22


@dataclass(frozen=True)
class _AxisGroup:
    """The rays of one dominant axis: indices into the flat ``V*rows*cols`` rays, and the
    in-slice grid ``g(k) = base + k * slope`` (normalised ``grid_sample`` coordinates,
    ``(R, 2)`` as (W, H)), the ray length per slice ``step`` (mm, ``(R,)``), and, only where
    some ray ends inside the slab, its first and last slice ``k_range`` (``(R, 2)``)."""

    axis: int
    n_slices: int
    rays: torch.Tensor  # (R,) int64
    base: torch.Tensor  # (R, 2) float32
    slope: torch.Tensor  # (R, 2) float32
    step: torch.Tensor  # (R,) float32
    k_range: torch.Tensor | None  # (R, 2) float32 or None


class Projector:
    """The operator ``A`` of one volume geometry and one cone-beam geometry on one device.

    Build it once and call :meth:`forward` / :meth:`adjoint` many times; the per-ray set-up
    (dominant axes and sampling lines) is computed here, the sampling grids chunk by chunk.

    Args:
        vol_geom: the voxel grid, volumes ``(nz, ny, nx)``.
        geom: ``V`` cone-beam views, projections ``(V, rows, cols)``.
        device: torch device of the operator; inputs must be on it.
        max_samples: bound on (slice, ray) points per chunk; default
            :func:`default_max_samples`.
    """

    def __init__(
        self,
        vol_geom: VolumeGeometry,
        geom: ConeBeamGeometry,
        device: torch.device | str = "cpu",
        max_samples: int | None = None,
    ):
        if not isinstance(vol_geom, VolumeGeometry):
            raise GeometryError(f"vol_geom must be a VolumeGeometry, got {type(vol_geom).__name__}")
        if not isinstance(geom, ConeBeamGeometry):
            raise GeometryError(f"geom must be a ConeBeamGeometry, got {type(geom).__name__}")
        self.vol_geom = vol_geom
        self.geom = geom
        self.device = torch.device(device)
        self.max_samples = int(max_samples) if max_samples is not None else default_max_samples(self.device)
        if self.max_samples < 1:
            raise GeometryError(f"max_samples must be >= 1, got {max_samples!r}")
        self.proj_shape = (geom.n_views, *geom.det_shape)
        self.groups = self._plan()

    # ------------------------------------------------------------------ set-up

    def _plan(self) -> list[_AxisGroup]:
        g, vg = self.geom, self.vol_geom
        rows, cols = g.det_shape
        cc = np.arange(cols) - (cols - 1) / 2.0
        rr = np.arange(rows) - (rows - 1) / 2.0
        # (V, rows, cols, 3) pixel centres, float64.
        pix = (
            g.det[:, None, None, :]
            + cc[None, None, :, None] * g.u[:, None, None, :]
            + rr[None, :, None, None] * g.v[:, None, None, :]
        )
        src = np.broadcast_to(g.src[:, None, None, :], pix.shape).reshape(-1, 3)  # (N, 3)
        d = pix.reshape(-1, 3) - src  # (N, 3)
        if np.any(np.all(d == 0, axis=1)):
            raise GeometryError("a detector pixel centre coincides with its source")
        delta = np.array([vg.voxel_size[_ZYX[i]] for i in range(3)])  # (dx, dy, dz) mm
        n_vox = np.array([vg.shape[_ZYX[i]] for i in range(3)])  # (nx, ny, nz)
        half = n_vox * delta / 2.0  # half extents, mm
        dominant = np.argmax(np.abs(d) / delta, axis=1)  # (N,)
        length = np.linalg.norm(d, axis=1)  # (N,)

        groups = []
        for a in (2, 1, 0):
            idx = np.flatnonzero(dominant == a)
            if idx.size == 0:
                continue
            _, ih, iw = _AXIS_LAYOUT[a]
            s, da = src[idx], d[idx]
            n_a, delta_a = n_vox[a], delta[a]
            c0 = -(n_a - 1) / 2.0 * delta_a  # position of slice 0 along a, mm
            inv = 1.0 / da[:, a]
            # Slice k: t_k = (c0 + k delta_a - s_a) / d_a; point = s + t_k d.
            t0 = (c0 - s[:, a]) * inv
            dt = delta_a * inv
            base = np.stack([(s[:, iw] + t0 * da[:, iw]) / half[iw], (s[:, ih] + t0 * da[:, ih]) / half[ih]], 1)
            slope = np.stack([dt * da[:, iw] / half[iw], dt * da[:, ih] / half[ih]], 1)
            step = delta_a * length[idx] * np.abs(inv)
            # Slices with 0 <= t_k <= 1 lie between source and pixel.
            k_a = (0.0 - t0) / dt
            k_b = (1.0 - t0) / dt
            k_lo, k_hi = np.minimum(k_a, k_b), np.maximum(k_a, k_b)
            k_range = None
            if np.any(k_lo > 0) or np.any(k_hi < n_a - 1):
                k_range = torch.as_tensor(np.stack([k_lo, k_hi], 1), dtype=torch.float32, device=self.device)
            groups.append(
                _AxisGroup(
                    axis=int(a),
                    n_slices=int(n_a),
                    rays=torch.as_tensor(idx, dtype=torch.int64, device=self.device),
                    base=torch.as_tensor(base, dtype=torch.float32, device=self.device),
                    slope=torch.as_tensor(slope, dtype=torch.float32, device=self.device),
                    step=torch.as_tensor(step, dtype=torch.float32, device=self.device),
                    k_range=k_range,
                )
            )
        return groups

    def _chunks(self, group: _AxisGroup):
        """Yield ``(ray slice, grid (n_a, R, 1, 2))`` for the chunks of one group."""
        n = group.rays.numel()
        per = max(1, self.max_samples // group.n_slices)
        k = torch.arange(group.n_slices, dtype=torch.float32, device=self.device)  # (n_a,)
        for lo in range(0, n, per):
            sl = slice(lo, min(n, lo + per))
            # (n_a, R, 2) in-slice points of every ray in every slice.
            grid = torch.addcmul(group.base[sl].unsqueeze(0), k[:, None, None], group.slope[sl].unsqueeze(0))
            if group.k_range is not None:
                kr = group.k_range[sl]
                outside = (k[:, None] < kr[None, :, 0] - 1e-4) | (k[:, None] > kr[None, :, 1] + 1e-4)  # (n_a, R)
                grid = grid.masked_fill(outside.unsqueeze(-1), _OUTSIDE)
            yield sl, grid.unsqueeze(2)  # (n_a, R, 1, 2)

    # ------------------------------------------------------------------ operators

    def _check(self, x: torch.Tensor, shape: tuple, what: str) -> None:
        if not isinstance(x, torch.Tensor):
            raise GeometryError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
        if tuple(x.shape) != tuple(shape):
            raise GeometryError(f"{what} has shape {tuple(x.shape)}, the geometry needs {tuple(shape)}")
        if x.dtype != torch.float32:
            raise GeometryError(f"{what} must be float32, got {x.dtype}; convert it explicitly")
        if x.device != self.device and not (x.device.type == self.device.type == "cuda" and self.device.index is None):
            raise GeometryError(f"{what} is on {x.device}, the projector on {self.device}")

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """Line integrals ``A x``: ``(nz, ny, nx)`` float32 -> ``(V, rows, cols)`` float32."""
        self._check(volume, self.vol_geom.shape, "volume")
        out = torch.zeros(int(np.prod(self.proj_shape)), dtype=torch.float32, device=volume.device)  # (V*rows*cols,)
        with torch.no_grad():
            for group in self.groups:
                perm, _, _ = _AXIS_LAYOUT[group.axis]
                slices = volume.permute(perm).contiguous().unsqueeze(1)  # (n_a, 1, H, W)
                for sl, grid in self._chunks(group):
                    samples = F.grid_sample(slices, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                    # (n_a, 1, R, 1) -> (R,)
                    out[group.rays[sl]] = samples.sum(dim=0).view(-1) * group.step[sl]
        return out.view(self.proj_shape)

    def adjoint(self, projections: torch.Tensor) -> torch.Tensor:
        """The exact transpose ``A^T y``: ``(V, rows, cols)`` float32 -> ``(nz, ny, nx)`` float32."""
        self._check(projections, self.proj_shape, "projections")
        flat = projections.reshape(-1)
        out = torch.zeros(self.vol_geom.shape, dtype=torch.float32, device=projections.device)  # (nz, ny, nx)
        with torch.no_grad():
            for group in self.groups:
                perm, _, _ = _AXIS_LAYOUT[group.axis]
                shape_a = tuple(self.vol_geom.shape[i] for i in perm)  # (n_a, H, W)
                dummy = torch.zeros((), dtype=torch.float32, device=out.device).expand(shape_a[0], 1, *shape_a[1:])
                acc = None
                for sl, grid in self._chunks(group):
                    weights = flat[group.rays[sl]] * group.step[sl]  # (R,)
                    grad_out = weights.view(1, 1, -1, 1).expand(group.n_slices, 1, weights.numel(), 1)
                    # Transpose of grid_sample w.r.t. its input (bilinear=0, zeros=0, align_corners=False).
                    grad_in, _ = torch.ops.aten.grid_sampler_2d_backward(
                        grad_out, dummy, grid, 0, 0, False, [True, False]
                    )
                    acc = grad_in if acc is None else acc.add_(grad_in)
                if acc is not None:
                    out += acc.squeeze(1).permute(_AXIS_UNPERMUTE[group.axis])
        return out

    __call__ = forward


def forward_project(volume: torch.Tensor, vol_geom: VolumeGeometry, geom: ConeBeamGeometry) -> torch.Tensor:
    """Cone-beam line integrals of ``volume`` (Joseph's method), on the volume's device.

    Args:
        volume: ``(nz, ny, nx)`` float32 tensor, e.g. attenuation in 1/mm.
        vol_geom: its voxel grid.
        geom: ``V`` views.

    Returns:
        ``(V, rows, cols)`` float32 line integrals (volume units x mm).
    """
    if not isinstance(volume, torch.Tensor):
        raise GeometryError(f"volume must be a torch.Tensor, got {type(volume).__name__}")
    return Projector(vol_geom, geom, volume.device).forward(volume)


def back_project(projections: torch.Tensor, vol_geom: VolumeGeometry, geom: ConeBeamGeometry) -> torch.Tensor:
    """The exact adjoint of :func:`forward_project`, on the projections' device.

    Args:
        projections: ``(V, rows, cols)`` float32 tensor.
        vol_geom: the voxel grid of the result.
        geom: the ``V`` views.

    Returns:
        ``(nz, ny, nx)`` float32 volume.
    """
    if not isinstance(projections, torch.Tensor):
        raise GeometryError(f"projections must be a torch.Tensor, got {type(projections).__name__}")
    return Projector(vol_geom, geom, projections.device).adjoint(projections)
