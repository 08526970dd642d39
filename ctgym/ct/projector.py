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
    """Default bound on (slice, ray) sample points per ``grid_sample`` call: 2^22 on CPU, 2^26 on CUDA.

    A call holds its sampling grid (8 bytes a point) and the samples (4 bytes a point), so
    the bounds are about 50 MB and 800 MB of working memory.
    """
    return 1 << 26 if torch.device(device).type == "cuda" else 1 << 22


# Rays planned together (one block of whole views), and the plan sizes kept for reuse.
_BLOCK_RAYS = {"cpu": 1 << 20, "cuda": 1 << 23}
_PLAN_CACHE_BYTES = {"cpu": 512 << 20, "cuda": 4 << 30}
# Per-ray plan storage: flat index (8), base (8), slope (8), step (4) bytes.
_PLAN_BYTES_PER_RAY = 28
# Rays are bucketed by their first and last slice in the volume, each in this many bins.
_N_BINS = 4
_EPS = 1e-3  # slices; ranges are widened by this much (samples beyond them are zero anyway)


@dataclass(frozen=True)
class _Chunk:
    """Rays of one dominant axis that meet the same run of slices ``k0 .. k0 + n_k - 1``.

    The in-slice point of ray ``r`` in slice ``k0 + j`` is ``base[r] + j * slope[r]``
    (normalised ``grid_sample`` coordinates, (W, H)); ``step`` is the ray's length between
    two slice planes (mm). ``t_range`` is set only where some ray's source or pixel lies inside
    the slab: the slices (relative to ``k0``) between source and pixel, others are masked.
    """

    axis: int
    k0: int
    n_k: int
    rays: torch.Tensor  # (R,) int64 flat indices into (V * rows * cols)
    base: torch.Tensor  # (R, 2) float32
    slope: torch.Tensor  # (R, 2) float32
    step: torch.Tensor  # (R,) float32
    t_range: torch.Tensor | None  # (R, 2) float32


class Projector:
    """The operator ``A`` of one volume geometry and one cone-beam geometry on one device.

    Build it once and call :meth:`forward` / :meth:`adjoint` many times. The per-ray set-up
    (dominant axis, sampling line, the run of slices the ray meets inside the volume) is
    computed for blocks of whole views and kept when it fits ``_PLAN_CACHE_BYTES``;
    ``cache_grids=True`` keeps the sampling grids as well (8 bytes per sample point; about
    20 % faster on CPU when the memory is there).

    Rays are bucketed by the first and last slice they meet inside the volume, so that each
    ``grid_sample`` call only visits the slices its rays cross (about three quarters of all
    slice-ray pairs for a cube seen from oblique directions). Rays that miss the volume give 0.

    Args:
        vol_geom: the voxel grid, volumes ``(nz, ny, nx)``.
        geom: ``V`` cone-beam views, projections ``(V, rows, cols)``.
        device: torch device of the operator; inputs must be on it.
        max_samples: bound on (slice, ray) points per ``grid_sample`` call; default
            :func:`default_max_samples`.
        cache_grids: keep the sampling grids between calls.
    """

    def __init__(
        self,
        vol_geom: VolumeGeometry,
        geom: ConeBeamGeometry,
        device: torch.device | str = "cpu",
        max_samples: int | None = None,
        cache_grids: bool = False,
    ):
        if not isinstance(vol_geom, VolumeGeometry):
            raise GeometryError(f"vol_geom must be a VolumeGeometry, got {type(vol_geom).__name__}")
        if not isinstance(geom, ConeBeamGeometry):
            raise GeometryError(f"geom must be a ConeBeamGeometry, got {type(geom).__name__}")
        self.vol_geom = vol_geom
        self.geom = geom
        self.device = torch.device(device)
        kind = "cuda" if self.device.type == "cuda" else "cpu"
        self.max_samples = int(max_samples) if max_samples is not None else default_max_samples(self.device)
        if self.max_samples < 1:
            raise GeometryError(f"max_samples must be >= 1, got {max_samples!r}")
        self.proj_shape = (geom.n_views, *geom.det_shape)
        rows, cols = geom.det_shape
        self._views_per_block = max(1, _BLOCK_RAYS[kind] // (rows * cols))
        self._blocks = [(lo, min(geom.n_views, lo + self._views_per_block))
                        for lo in range(0, geom.n_views, self._views_per_block)]
        n_rays = geom.n_views * rows * cols
        self._plans: list[list[_Chunk]] | None = None
        self._grids: list[list[torch.Tensor]] | None = None
        if cache_grids or n_rays * _PLAN_BYTES_PER_RAY <= _PLAN_CACHE_BYTES[kind]:
            self._plans = [self._plan_block(lo, hi) for lo, hi in self._blocks]
        if cache_grids:
            self._grids = [[self._grid(c) for c in plan] for plan in self._plans]

    # ------------------------------------------------------------------ set-up

    @property
    def chunks(self) -> list[_Chunk]:
        """All chunks of the plan (computed now if not kept)."""
        plans = self._plans if self._plans is not None else [self._plan_block(lo, hi) for lo, hi in self._blocks]
        return [c for plan in plans for c in plan]

    def _plan_block(self, v_lo: int, v_hi: int) -> list[_Chunk]:
        """Plan the rays of views ``v_lo .. v_hi - 1`` (float64 on the device, stored float32)."""
        g, vg, dev = self.geom, self.vol_geom, self.device
        f64 = {"dtype": torch.float64, "device": dev}
        rows, cols = g.det_shape
        src, det, u, v = (torch.tensor(getattr(g, n)[v_lo:v_hi], **f64)
                          for n in ("src", "det", "u", "v"))
        cc = torch.arange(cols, **f64) - (cols - 1) / 2.0
        rr = torch.arange(rows, **f64) - (rows - 1) / 2.0
        # (B, rows, cols, 3) pixel centres minus the source: the ray directions.
        d = (det - src)[:, None, None, :] + cc[None, None, :, None] * u[:, None, None, :] \
            + rr[None, :, None, None] * v[:, None, None, :]
        d = d.reshape(-1, 3)  # (N, 3)
        n_pix = rows * cols
        view = torch.arange(v_hi - v_lo, device=dev).repeat_interleave(n_pix)  # (N,)
        if bool((d == 0).all(dim=1).any()):
            raise GeometryError("a detector pixel centre coincides with its source")
        delta = torch.tensor([vg.voxel_size[_ZYX[i]] for i in range(3)], **f64)  # (dx, dy, dz) mm
        n_vox = [vg.shape[_ZYX[i]] for i in range(3)]  # (nx, ny, nz)
        half = torch.tensor(n_vox, **f64) * delta / 2.0  # half extents, mm
        dominant = torch.argmax(d.abs() / delta, dim=1)  # (N,)
        first_ray = v_lo * n_pix

        chunks: list[_Chunk] = []
        for a in (2, 1, 0):
            idx = torch.nonzero(dominant == a).view(-1)
            if idx.numel() == 0:
                continue
            _, ih, iw = _AXIS_LAYOUT[a]
            s, da = src[view[idx]], d[idx]  # (R, 3)
            n_a, delta_a = n_vox[a], float(delta[a])
            c0 = -(n_a - 1) / 2.0 * delta_a  # position of slice 0 along a, mm
            inv = 1.0 / da[:, a]
            # Slice k: t_k = (c0 + k delta_a - s_a) / d_a, point = s + t_k d (t = 0 source, 1 pixel).
            t0 = (c0 - s[:, a]) * inv
            dt = delta_a * inv
            wh = [iw, ih]
            base = torch.stack([(s[:, i] + t0 * da[:, i]) / half[i] for i in wh], 1)  # (R, 2)
            slope = torch.stack([dt * da[:, i] / half[i] for i in wh], 1)  # (R, 2)
            step = delta_a * torch.linalg.vector_norm(da, dim=1) * inv.abs()  # (R,)
            # Slices where the point is inside the support (-1 - 1/n, 1 + 1/n) of both in-slice axes.
            lo = torch.zeros_like(t0)
            hi = torch.full_like(t0, n_a - 1.0)
            for col, i in enumerate(wh):
                lim = 1.0 + 1.0 / n_vox[i]
                b, sl = base[:, col], slope[:, col]
                flat = sl == 0
                safe = torch.where(flat, torch.ones_like(sl), sl)
                k1, k2 = (-lim - b) / safe, (lim - b) / safe
                inside = b.abs() < lim
                big = torch.full_like(b, float(n_a) + 1.0)
                lo = torch.maximum(lo, torch.where(flat, torch.where(inside, -big, big), torch.minimum(k1, k2)))
                hi = torch.minimum(hi, torch.where(flat, torch.where(inside, big, -big), torch.maximum(k1, k2)))
            # Slices between source (t = 0) and pixel (t = 1).
            ka, kb = -t0 / dt, (1.0 - t0) / dt
            t_lo, t_hi = torch.minimum(ka, kb), torch.maximum(ka, kb)
            needs_mask = (t_lo > lo - _EPS) | (t_hi < hi + _EPS)
            k_in = torch.ceil(torch.maximum(lo, t_lo) - _EPS).clamp_min(0)
            k_out = torch.floor(torch.minimum(hi, t_hi) + _EPS).clamp_max(n_a - 1)
            keep = torch.nonzero(k_in <= k_out).view(-1)
            if keep.numel() == 0:
                continue
            width = n_a / _N_BINS
            bucket = torch.floor(k_in[keep] / width) * _N_BINS + torch.floor(k_out[keep] / width)
            bucket, order = torch.sort(bucket, stable=True)
            keep = keep[order]
            _, counts = torch.unique_consecutive(bucket, return_counts=True)
            for sel in torch.split(keep, counts.tolist()):
                k0 = int(k_in[sel].min())
                n_k = int(k_out[sel].max()) - k0 + 1
                per = max(1, self.max_samples // n_k)
                for part in torch.split(sel, per):
                    mask = bool(needs_mask[part].any())
                    chunks.append(_Chunk(
                        axis=int(a),
                        k0=k0,
                        n_k=n_k,
                        rays=idx[part] + first_ray,
                        base=(base[part] + k0 * slope[part]).float(),
                        slope=slope[part].float(),
                        step=step[part].float(),
                        t_range=torch.stack([t_lo[part], t_hi[part]], 1).sub(k0).float() if mask else None,
                    ))
        return chunks

    def _grid(self, chunk: _Chunk) -> torch.Tensor:
        """The sampling grid of a chunk, ``(n_k, R, 1, 2)`` float32."""
        j = torch.arange(chunk.n_k, dtype=torch.float32, device=self.device)  # (n_k,)
        grid = torch.addcmul(chunk.base.unsqueeze(0), j[:, None, None], chunk.slope.unsqueeze(0))  # (n_k, R, 2)
        if chunk.t_range is not None:
            tr = chunk.t_range
            outside = (j[:, None] < tr[None, :, 0] - 1e-4) | (j[:, None] > tr[None, :, 1] + 1e-4)  # (n_k, R)
            grid = grid.masked_fill(outside.unsqueeze(-1), _OUTSIDE)
        return grid.unsqueeze(2)

    def _iter_chunks(self):
        """Yield ``(chunk, grid)`` over the whole plan, from the caches where kept."""
        for b, (lo, hi) in enumerate(self._blocks):
            plan = self._plans[b] if self._plans is not None else self._plan_block(lo, hi)
            for c, chunk in enumerate(plan):
                yield chunk, (self._grids[b][c] if self._grids is not None else self._grid(chunk))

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
            slices: dict[int, torch.Tensor] = {}
            for chunk, grid in self._iter_chunks():
                if chunk.axis not in slices:  # (n_a, 1, H, W), the slices along the dominant axis
                    slices[chunk.axis] = volume.permute(_AXIS_LAYOUT[chunk.axis][0]).contiguous().unsqueeze(1)
                vol_k = slices[chunk.axis][chunk.k0:chunk.k0 + chunk.n_k]  # (n_k, 1, H, W)
                samples = F.grid_sample(vol_k, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                # (n_k, 1, R, 1) -> (R,)
                out[chunk.rays] = samples.sum(dim=0).view(-1) * chunk.step
        return out.view(self.proj_shape)

    def adjoint(self, projections: torch.Tensor) -> torch.Tensor:
        """The exact transpose ``A^T y``: ``(V, rows, cols)`` float32 -> ``(nz, ny, nx)`` float32."""
        self._check(projections, self.proj_shape, "projections")
        flat = projections.reshape(-1)
        acc: dict[int, torch.Tensor] = {}
        zero = torch.zeros((), dtype=torch.float32, device=projections.device)
        with torch.no_grad():
            for chunk, grid in self._iter_chunks():
                perm, _, _ = _AXIS_LAYOUT[chunk.axis]
                shape_a = tuple(self.vol_geom.shape[i] for i in perm)  # (n_a, H, W)
                if chunk.axis not in acc:
                    acc[chunk.axis] = torch.zeros((shape_a[0], 1, *shape_a[1:]), dtype=torch.float32,
                                                  device=projections.device)
                weights = flat[chunk.rays] * chunk.step  # (R,)
                grad_out = weights.view(1, 1, -1, 1).expand(chunk.n_k, 1, weights.numel(), 1)
                dummy = zero.expand(chunk.n_k, 1, *shape_a[1:])
                # Transpose of grid_sample w.r.t. its input (bilinear=0, zeros=0, align_corners=False).
                grad_in, _ = torch.ops.aten.grid_sampler_2d_backward(grad_out, dummy, grid, 0, 0, False, [True, False])
                acc[chunk.axis][chunk.k0:chunk.k0 + chunk.n_k] += grad_in
            out = torch.zeros(self.vol_geom.shape, dtype=torch.float32, device=projections.device)  # (nz, ny, nx)
            for a, vol_a in acc.items():
                out += vol_a.squeeze(1).permute(_AXIS_UNPERMUTE[a])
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
