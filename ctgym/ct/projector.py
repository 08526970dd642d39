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

Rays are grouped by dominant axis and by the run of slices they cross inside the volume: the
volume is permuted once per axis so that its slices along ``a`` are the batch dimension of
``torch.nn.functional.grid_sample``, and the sampling grid of a chunk holds, for each of its
slices, the in-slice point of each of its rays. The
adjoint ``back_project`` runs the transpose of exactly that computation (PyTorch's
``grid_sampler_2d_backward``, which scatters with the same bilinear weights), so
``<A x, y> = <x, A^T y>`` up to float32 rounding. CPU and CUDA run the same code; memory is
bounded by processing rays in chunks of at most ``max_samples`` (slice, ray) points.

``Projector`` holds the per-ray set-up of one geometry for reuse (e.g. across CG iterations);
``forward_project`` and ``back_project`` are the public one-shot functions.

On the CPU a projector can also keep ``A`` itself (:meth:`Projector.keep_matrix`): the same
bilinear weights, read off the sampling grids once, as a SciPy CSR matrix and its transpose.
``forward`` and ``adjoint`` are then sparse products, about three times faster than
``grid_sample`` and its backward for reconstruction-sized views, for about 64 bytes per
(slice, ray) point instead of the grids' 8; results agree to float32 rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse
import torch
import torch.nn.functional as F

from ctgym.cache import LRUCache
from ctgym.errors import GeometryError
from ctgym.geometry import ConeBeamGeometry, VolumeGeometry

__all__ = ["Projector", "back_project", "clear_plan_cache", "default_max_samples", "forward_project"]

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


# Rays planned together (one block of whole views; the set-up's float64 temporaries take about
# 400 bytes a ray while it runs), and the plan sizes kept for reuse.
_BLOCK_RAYS = {"cpu": 1 << 19, "cuda": 1 << 23}
_PLAN_CACHE_BYTES = {"cpu": 512 << 20, "cuda": 4 << 30}
# Per-ray plan storage: flat index (8), base (8), slope (8), step (4) bytes.
_PLAN_BYTES_PER_RAY = 28
# Rays are bucketed by their first and last slice in the volume, each in this many bins.
_N_BINS = 4
_EPS = 1e-3  # slices; ranges are widened by this much (samples beyond them are zero anyway)


# Per-view plans (the ray table of :meth:`Projector._ray_table`) are cached for views of at most
# this many rays (reconstruction-sized detectors, planned again and again as a pool of views
# grows), up to this many bytes per device kind, least recently used first out. The CPU bound
# holds the loop views of an episode at the CPU scales; views of earlier episodes on random
# samples never recur and would only grow the process.
_VIEW_CACHE_MAX_RAYS = 1 << 14
_VIEW_CACHE_BYTES = {"cpu": 32 << 20, "cuda": 1 << 30}


def _table_bytes(table: tuple) -> int:
    """Bytes of a per-view ray table (the tensors it holds)."""
    return sum(t.numel() * t.element_size() for t in table)


_EMPTY_VIEW = ()  # a cached view none of whose rays meets the volume
_VIEW_PLANS = {kind: LRUCache(max_bytes=size, sizeof=_table_bytes) for kind, size in _VIEW_CACHE_BYTES.items()}
"""Per-view plans by device kind, keyed by :func:`_view_key`."""


def _plans(key: tuple) -> LRUCache:
    """The plan cache of the device kind of ``key``."""
    return _VIEW_PLANS["cuda" if key[2].startswith("cuda") else "cpu"]


def clear_plan_cache() -> None:
    """Forget the cached per-view plans (they are only a speed-up; results never depend on them)."""
    for cache in _VIEW_PLANS.values():
        cache.clear()


def _view_key(vol_geom: VolumeGeometry, device: torch.device, geom: ConeBeamGeometry, i: int) -> tuple:
    """Cache key of view ``i``: the grid, the device and the view's exact float64 geometry."""
    vec = np.concatenate([geom.src[i], geom.det[i], geom.u[i], geom.v[i]]).astype(np.float64).tobytes()
    return (vol_geom.shape, vol_geom.voxel_size, str(device), tuple(geom.det_shape), vec)


def _split_views(table: tuple | None, n_views: int, n_px: int) -> list:
    """Cut a ray table of ``n_views`` views into per-view tables (ray indices local to the view)."""
    if table is None:
        return [_EMPTY_VIEW] * n_views
    view = torch.div(table[0], n_px, rounding_mode="floor")
    counts = torch.bincount(view, minlength=n_views).tolist()
    parts = [torch.split(t, counts) for t in table]
    out = []
    for j in range(n_views):
        if counts[j] == 0:
            out.append(_EMPTY_VIEW)
            continue
        fields = [p[j].clone() for p in parts]  # own storage: the cache must not pin the whole block
        fields[0] = fields[0] - j * n_px
        out.append(tuple(fields))
    return out


def _join_views(tables: list, n_px: int) -> tuple | None:
    """The ray table of consecutive views from their per-view tables (inverse of :func:`_split_views`)."""
    present = [(j, t) for j, t in enumerate(tables) if t is not _EMPTY_VIEW and t is not None]
    if not present:
        return None
    fields = []
    for f in range(len(present[0][1])):
        if f == 0:
            fields.append(torch.cat([t[0] + j * n_px for j, t in present]))
        else:
            fields.append(torch.cat([t[f] for _, t in present]))
    return tuple(fields)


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
    ``cache_grids=True`` keeps the sampling grids as well (8 bytes per sample point; faster on
    CPU when the memory is there).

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
        share_plans: take and put per-view plans in the module's cache (views planned again and
            again, as a reconstruction's are); ``False`` for views planned once (a simulation on
            a grid of its own), which would only crowd the cache.
    """

    def __init__(
        self,
        vol_geom: VolumeGeometry,
        geom: ConeBeamGeometry,
        device: torch.device | str = "cpu",
        max_samples: int | None = None,
        cache_grids: bool = False,
        share_plans: bool = True,
    ):
        if not isinstance(vol_geom, VolumeGeometry):
            raise GeometryError(f"vol_geom must be a VolumeGeometry, got {type(vol_geom).__name__}")
        if not isinstance(geom, ConeBeamGeometry):
            raise GeometryError(f"geom must be a ConeBeamGeometry, got {type(geom).__name__}")
        self.vol_geom = vol_geom
        self.geom = geom
        self.device = torch.device(device)
        self._share_plans = bool(share_plans)
        kind = "cuda" if self.device.type == "cuda" else "cpu"
        self.max_samples = int(max_samples) if max_samples is not None else default_max_samples(self.device)
        if self.max_samples < 1:
            raise GeometryError(f"max_samples must be >= 1, got {max_samples!r}")
        self.proj_shape = (geom.n_views, *geom.det_shape)
        rows, cols = geom.det_shape
        self._views_per_block = max(1, _BLOCK_RAYS[kind] // (rows * cols))
        self._blocks = [
            (lo, min(geom.n_views, lo + self._views_per_block)) for lo in range(0, geom.n_views, self._views_per_block)
        ]
        n_rays = geom.n_views * rows * cols
        self._plans: list[list[_Chunk]] | None = None
        self._grids: list[list[torch.Tensor]] | None = None
        self._matrix: tuple[sparse.csr_matrix, sparse.csr_matrix] | None = None  # (A, A^T)
        if n_rays * _PLAN_BYTES_PER_RAY <= _PLAN_CACHE_BYTES[kind]:
            self._plans = [self._plan_block(lo, hi) for lo, hi in self._blocks]
        if cache_grids:
            self.keep_grids()

    def grid_bytes(self) -> int:
        """Memory the kept sampling grids take (or would take), bytes."""
        return sum(8 * c.n_k * c.rays.numel() for c in self.chunks)

    @property
    def grids_kept(self) -> bool:
        """Whether the sampling grids are kept between calls."""
        return self._grids is not None

    def keep_grids(self, max_bytes: int | None = None) -> bool:
        """Keep the sampling grids from now on if they fit ``max_bytes`` (default: always).

        Returns whether they are kept.
        """
        if self._grids is not None:
            return True
        if max_bytes is not None and self.grid_bytes() > max_bytes:
            return False
        if self._plans is None:
            self._plans = [self._plan_block(lo, hi) for lo, hi in self._blocks]
        self._grids = [[self._grid(c) for c in plan] for plan in self._plans]
        return True

    def kept_bytes(self) -> int:
        """Memory this projector keeps between calls: its matrices, else its sampling grids, bytes."""
        if self.matrix_kept:
            return self.matrix_bytes()
        return self.grid_bytes() if self.grids_kept else 0

    def matrix_bytes(self) -> int:
        """Memory ``A`` and ``A^T`` take as CSR matrices, bytes; before :meth:`keep_matrix`, an
        upper bound (four bilinear weights of 4 + 4 bytes per (slice, ray) point, twice)."""
        if self._matrix is not None:
            return sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in self._matrix)
        return sum(64 * c.n_k * c.rays.numel() for c in self.chunks)

    @property
    def matrix_kept(self) -> bool:
        """Whether ``A`` is kept as a sparse matrix (``forward`` and ``adjoint`` use it)."""
        return self._matrix is not None

    def keep_matrix(self, max_bytes: int | None = None) -> bool:
        """Keep ``A`` and ``A^T`` as SciPy CSR matrices if they fit ``max_bytes`` (default: always).

        CPU only (``False`` on other devices). The matrix holds exactly the bilinear weights
        ``grid_sample`` applies (``align_corners=False``, zero padding) times each ray's step,
        rows the flat rays of ``(V, rows, cols)``, columns the flat voxels of ``(nz, ny, nx)``.
        Returns whether it is kept.
        """
        if self._matrix is not None:
            return True
        if self.device.type != "cpu" or (max_bytes is not None and self.matrix_bytes() > max_bytes):
            return False
        rows_, cols_, vals_ = [], [], []
        for chunk, grid in self._iter_chunks():
            r, c, v = self._chunk_entries(chunk, grid)
            rows_.append(r)
            cols_.append(c)
            vals_.append(v)
        shape = (int(np.prod(self.proj_shape)), self.vol_geom.n_voxels)
        if rows_:
            coo = sparse.coo_matrix(
                (np.concatenate(vals_), (np.concatenate(rows_), np.concatenate(cols_))), shape=shape, dtype=np.float32
            )
            coo.has_canonical_format = True  # no (ray, voxel) pair twice: skip the duplicate sort
            a = coo.tocsr()
        else:
            a = sparse.csr_matrix(shape, dtype=np.float32)
        self._matrix = (a, a.T.tocsr())
        self._grids = None  # the matrix replaces them
        return True

    def _chunk_entries(self, chunk: _Chunk, grid: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The non-zero entries ``(ray, voxel, weight)`` of a chunk: ``grid_sample``'s bilinear
        weights (``align_corners=False``, zeros outside, float32 as it computes them) times the
        ray's step; int64, int64, float32 arrays."""
        perm = _AXIS_LAYOUT[chunk.axis][0]
        n_h, n_w = (self.vol_geom.shape[i] for i in perm[1:])
        strides = [int(np.prod(self.vol_geom.shape[i + 1 :])) for i in range(3)]  # of (z, y, x)
        s_a, s_h, s_w = (strides[i] for i in perm)
        g = grid[:, :, 0, :].cpu().numpy()  # (n_k, R, 2) as (W, H)
        ix = ((g[..., 0] + np.float32(1)) * np.float32(n_w) - np.float32(1)) / np.float32(2)
        iy = ((g[..., 1] + np.float32(1)) * np.float32(n_h) - np.float32(1)) / np.float32(2)
        x0, y0 = np.floor(ix), np.floor(iy)
        fx, fy = ix - x0, iy - y0
        gx, gy = 1 - fx, 1 - fy
        weights = np.stack([gx * gy, fx * gy, gx * fy, fx * fy]) * chunk.step.cpu().numpy()  # (4, n_k, R)
        xx = x0.astype(np.int64)[None] + np.array([0, 1, 0, 1])[:, None, None]
        yy = y0.astype(np.int64)[None] + np.array([0, 0, 1, 1])[:, None, None]
        ok = (xx >= 0) & (xx < n_w) & (yy >= 0) & (yy < n_h) & (weights > 0)  # (4, n_k, R)
        k = np.arange(chunk.k0, chunk.k0 + chunk.n_k, dtype=np.int64)[None, :, None]
        voxel = k * s_a + yy * s_h + xx * s_w
        ray = np.broadcast_to(chunk.rays.cpu().numpy()[None, None, :], ok.shape)
        return ray[ok], voxel[ok], weights[ok].astype(np.float32)

    # ------------------------------------------------------------------ set-up

    @property
    def chunks(self) -> list[_Chunk]:
        """All chunks of the plan (computed now if not kept)."""
        plans = self._plans if self._plans is not None else [self._plan_block(lo, hi) for lo, hi in self._blocks]
        return [c for plan in plans for c in plan]

    def _ray_table(self, views: np.ndarray) -> tuple | None:
        """Per-ray set-up of the views ``views`` (indices into the geometry), in one vectorised pass.

        Returns ``None`` if no ray meets the volume, else the tuple of :data:`_TABLE_FIELDS`
        for the rays that do, in ray order: ``ray`` (int64 flat index into
        ``(len(views), rows, cols)``), ``axis`` (int64), and float64 ``k_in``, ``k_out`` (first
        and last slice met), ``base_w``, ``base_h`` (normalised in-slice point at slice 0),
        ``slope_w``, ``slope_h`` (its change per slice), ``step`` (mm), ``t_lo``, ``t_hi``
        (slices between source and pixel), and bool ``needs_mask``.
        """
        g, vg, dev = self.geom, self.vol_geom, self.device
        f64 = {"dtype": torch.float64, "device": dev}
        rows, cols = g.det_shape
        n_rays = len(views) * rows * cols
        if n_rays == 0:
            return None
        # Every per-ray quantity is kept as separate contiguous (N,) components: PyTorch's
        # elementwise kernels are many times slower on (N, 3) arrays with broadcast columns.
        src, det, u, v = (torch.tensor(getattr(g, n)[views], **f64) for n in ("src", "det", "u", "v"))
        cc = (torch.arange(cols, **f64) - (cols - 1) / 2.0)[None, None, :]  # (1, 1, cols)
        rr = (torch.arange(rows, **f64) - (rows - 1) / 2.0)[None, :, None]  # (1, rows, 1)
        d_xyz, s_xyz = [], []
        for i in range(3):
            # (B, rows, cols) -> (N,): pixel centre minus source, and the source.
            src_i, u_i, v_i = src[:, i, None, None], u[:, i, None, None], v[:, i, None, None]
            d_xyz.append((det[:, i, None, None] - src_i + cc * u_i + rr * v_i).reshape(-1))
            s_xyz.append(src_i.expand(-1, rows, cols).reshape(-1))
        length = torch.sqrt(d_xyz[0] ** 2 + d_xyz[1] ** 2 + d_xyz[2] ** 2)  # (N,)
        if bool((length == 0).any()):
            raise GeometryError("a detector pixel centre coincides with its source")
        delta = [vg.voxel_size[_ZYX[i]] for i in range(3)]  # (dx, dy, dz) mm
        n_vox = [vg.shape[_ZYX[i]] for i in range(3)]  # (nx, ny, nz)
        half = [n * dd / 2.0 for n, dd in zip(n_vox, delta, strict=True)]  # half extents, mm
        ax, ay, az = (d_xyz[i].abs() / delta[i] for i in range(3))
        # Dominant axis (xyz index), ties to the lower index as argmax does.
        a = torch.where((ax >= ay) & (ax >= az), 0, torch.where(ay >= az, 1, 2))  # (N,)
        is_x, is_z = a == 0, a == 2

        def per_axis(values):  # a per-axis table looked up for every ray
            return torch.tensor(values, **f64)[a]

        # Along the dominant axis; the in-slice axes W (x, or y for x slices) and H (z, or y for z slices).
        d_a = torch.where(is_x, d_xyz[0], torch.where(is_z, d_xyz[2], d_xyz[1]))
        s_a = torch.where(is_x, s_xyz[0], torch.where(is_z, s_xyz[2], s_xyz[1]))
        d_w, s_w = torch.where(is_x, d_xyz[1], d_xyz[0]), torch.where(is_x, s_xyz[1], s_xyz[0])
        d_h, s_h = torch.where(is_z, d_xyz[1], d_xyz[2]), torch.where(is_z, s_xyz[1], s_xyz[2])
        n_a, delta_a = per_axis(n_vox), per_axis(delta)
        half_w, half_h = per_axis([half[1], half[0], half[0]]), per_axis([half[2], half[2], half[1]])
        n_w, n_h = per_axis([n_vox[1], n_vox[0], n_vox[0]]), per_axis([n_vox[2], n_vox[2], n_vox[1]])
        inv = 1.0 / d_a
        # Slice k at c0 + k delta_a; t_k = (c0 + k delta_a - s_a) / d_a, point s + t_k d (t = 0 source, 1 pixel).
        t0 = (-(n_a - 1.0) / 2.0 * delta_a - s_a) * inv
        dt = delta_a * inv
        # Normalised grid_sample coordinates of slice 0, and their change per slice.
        base_w, base_h = (s_w + t0 * d_w) / half_w, (s_h + t0 * d_h) / half_h
        slope_w, slope_h = dt * d_w / half_w, dt * d_h / half_h
        step = delta_a * length * inv.abs()  # (N,) mm
        # Slices where the point is inside the support (-1 - 1/n, 1 + 1/n) of both in-slice axes.
        lo, hi = torch.zeros_like(t0), n_a - 1.0
        for b, sl, n in ((base_w, slope_w, n_w), (base_h, slope_h, n_h)):
            lim = 1.0 + 1.0 / n
            flat = sl == 0
            safe = torch.where(flat, 1.0, sl)
            k1, k2 = (-lim - b) / safe, (lim - b) / safe
            inside = b.abs() < lim
            big = n_a + 1.0
            lo = torch.maximum(lo, torch.where(flat, torch.where(inside, -big, big), torch.minimum(k1, k2)))
            hi = torch.minimum(hi, torch.where(flat, torch.where(inside, big, -big), torch.maximum(k1, k2)))
        # Slices between source and pixel.
        ka, kb = -t0 / dt, (1.0 - t0) / dt
        t_lo, t_hi = torch.minimum(ka, kb), torch.maximum(ka, kb)
        needs_mask = (t_lo > lo - _EPS) | (t_hi < hi + _EPS)
        k_in = torch.ceil(torch.maximum(lo, t_lo) - _EPS).clamp_min(0.0)
        k_out = torch.minimum(torch.floor(torch.minimum(hi, t_hi) + _EPS), n_a - 1.0)
        keep = torch.nonzero(k_in <= k_out).view(-1)
        if keep.numel() == 0:
            return None
        return (
            keep,
            a[keep],
            k_in[keep],
            k_out[keep],
            base_w[keep],
            base_h[keep],
            slope_w[keep],
            slope_h[keep],
            step[keep],
            t_lo[keep],
            t_hi[keep],
            needs_mask[keep],
        )

    def _plan_block(self, v_lo: int, v_hi: int) -> list[_Chunk]:
        """Plan the rays of views ``v_lo .. v_hi - 1`` (float64 on the device, stored float32).

        The per-ray geometry (:meth:`_ray_table`) of views small enough is taken from the
        module's per-view cache where an identical view was planned before on the same grid;
        the others are computed in one vectorised pass. The rays that meet the volume are then
        sorted by (dominant axis, slice bucket) once, so that every chunk is a contiguous slice.
        """
        g, vg, dev = self.geom, self.vol_geom, self.device
        rows, cols = g.det_shape
        n_px = rows * cols
        if v_hi <= v_lo or n_px == 0:
            return []
        views = np.arange(v_lo, v_hi)
        if n_px <= _VIEW_CACHE_MAX_RAYS and self._share_plans:
            keys = [_view_key(vg, dev, g, i) for i in views]
            tables = [_plans(k).get(k) for k in keys]
            missing = [j for j, t in enumerate(tables) if t is None]
            if missing:
                new = self._ray_table(views[missing])
                for j, t in zip(missing, _split_views(new, len(missing), n_px), strict=True):
                    tables[j] = t
                    _plans(keys[j]).put(keys[j], t)
            table = _join_views(tables, n_px)
        else:
            table = self._ray_table(views)
        if table is None:
            return []
        keep, a, k_in, k_out, base_w, base_h, slope_w, slope_h, step, t_lo, t_hi, needs_mask = table
        f64 = {"dtype": torch.float64, "device": dev}
        n_a = torch.tensor([vg.shape[_ZYX[i]] for i in range(3)], **f64)[a]

        # Sort the rays that meet the volume by (axis, first-slice bin, last-slice bin).
        width = n_a / _N_BINS
        key = (a * _N_BINS + torch.floor(k_in / width).long()) * _N_BINS + torch.floor(k_out / width).long()
        # Small integer keys sort an order of magnitude faster than float64 ones on CPU.
        key, order = torch.sort(key.to(torch.uint8 if 3 * _N_BINS**2 <= 256 else torch.int16), stable=True)
        keep = keep[order]
        _, counts = torch.unique_consecutive(key, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        seg = torch.repeat_interleave(torch.arange(counts.numel(), device=dev), counts)  # (K,) bucket of each ray
        k_in, k_out = k_in[order], k_out[order]
        k0 = torch.full((counts.numel(),), float("inf"), **f64).scatter_reduce(0, seg, k_in, "amin")
        k1_b = torch.full((counts.numel(),), -1.0, **f64).scatter_reduce(0, seg, k_out, "amax")
        k0_ray = k0[seg]
        sw, sh = slope_w[order], slope_h[order]
        # (K, 2) as (W, H), referred to the bucket's first slice.
        base_k = torch.stack([base_w[order] + k0_ray * sw, base_h[order] + k0_ray * sh], 1).float()
        slope_k = torch.stack([sw, sh], 1).float()
        step_k = step[order].float()
        rays_k = keep + v_lo * rows * cols
        mask_k = needs_mask[order]
        any_mask = bool(mask_k.any())
        if any_mask:
            t_k = torch.stack([t_lo[order] - k0_ray, t_hi[order] - k0_ray], 1).float()  # (K, 2)
        a_k = a[order]

        # Chunk boundaries: each bucket split so that a chunk has at most max_samples points.
        parts = []  # (start, stop, axis, k0, n_k)
        meta = torch.stack([starts.double(), counts.double(), k0, k1_b, a_k[starts].double()], 1).tolist()
        for start, count, b_k0, b_k1, axis in meta:
            start, stop, b_k0, n_k = int(start), int(start + count), int(b_k0), int(b_k1) - int(b_k0) + 1
            per = max(1, self.max_samples // n_k)
            parts += [(i, min(stop, i + per), int(axis), b_k0, n_k) for i in range(start, stop, per)]
        if any_mask:
            cum = torch.cumsum(torch.cat([mask_k.new_zeros(1), mask_k]).long(), 0)
            bounds = torch.tensor([[p[0], p[1]] for p in parts], device=dev)
            masked = (cum[bounds[:, 1]] > cum[bounds[:, 0]]).tolist()
        else:
            masked = [False] * len(parts)
        chunks: list[_Chunk] = []
        for (lo_i, hi_i, axis, b_k0, n_k), with_mask in zip(parts, masked, strict=True):
            sl = slice(lo_i, hi_i)
            chunks.append(
                _Chunk(
                    axis=axis,
                    k0=b_k0,
                    n_k=n_k,
                    rays=rays_k[sl],
                    base=base_k[sl],
                    slope=slope_k[sl],
                    step=step_k[sl],
                    t_range=t_k[sl] if with_mask else None,
                )
            )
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

    def check_tensor(self, x: torch.Tensor, shape: tuple, what: str) -> None:
        """Raise GeometryError unless ``x`` is a float32 tensor of ``shape`` on the projector's device."""
        if not isinstance(x, torch.Tensor):
            raise GeometryError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
        if tuple(x.shape) != tuple(shape):
            raise GeometryError(f"{what} has shape {tuple(x.shape)}, the geometry needs {tuple(shape)}")
        if x.dtype != torch.float32:
            raise GeometryError(f"{what} must be float32, got {x.dtype}; convert it explicitly")
        if x.device != self.device and not (x.device.type == self.device.type == "cuda" and self.device.index is None):
            raise GeometryError(f"{what} is on {x.device}, the projector on {self.device}")

    def _channels(self, x: torch.Tensor, shape: tuple, what: str) -> int | None:
        """Check ``x`` as ``shape`` or ``(C, *shape)``; the number of channels, or None for the former."""
        if isinstance(x, torch.Tensor) and x.ndim == len(shape) + 1:
            self.check_tensor(x, (x.shape[0], *shape), what)
            return int(x.shape[0])
        self.check_tensor(x, shape, what)
        return None

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """Line integrals ``A x``: ``(nz, ny, nx)`` float32 -> ``(V, rows, cols)`` float32.

        A leading channel dimension is projected channel by channel in the same pass (the
        sampling grids are shared): ``(C, nz, ny, nx) -> (C, V, rows, cols)``.
        """
        n_c = self._channels(volume, self.vol_geom.shape, "volume")
        vols = volume.unsqueeze(0) if n_c is None else volume  # (C, nz, ny, nx)
        c = vols.shape[0]
        if self._matrix is not None:
            out = _sparse_apply(self._matrix[0], vols.reshape(c, -1)).view(c, *self.proj_shape)
            return out[0] if n_c is None else out
        out = torch.zeros(
            (c, int(np.prod(self.proj_shape))), dtype=torch.float32, device=volume.device
        )  # (C, V*rows*cols)
        with torch.no_grad():
            slices: dict[int, torch.Tensor] = {}
            for chunk, grid in self._iter_chunks():
                if chunk.axis not in slices:  # (n_a, C, H, W), the slices along the dominant axis
                    perm = tuple(1 + i for i in _AXIS_LAYOUT[chunk.axis][0])
                    slices[chunk.axis] = vols.permute(perm[0], 0, *perm[1:]).contiguous()
                vol_k = slices[chunk.axis][chunk.k0 : chunk.k0 + chunk.n_k]  # (n_k, C, H, W)
                samples = F.grid_sample(vol_k, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                # (n_k, C, R, 1) -> (C, R)
                out[:, chunk.rays] = samples.sum(dim=0).view(c, -1) * chunk.step
        out = out.view(c, *self.proj_shape)
        return out[0] if n_c is None else out

    def adjoint(self, projections: torch.Tensor) -> torch.Tensor:
        """The exact transpose ``A^T y``: ``(V, rows, cols)`` float32 -> ``(nz, ny, nx)`` float32.

        With a leading channel dimension, ``(C, V, rows, cols) -> (C, nz, ny, nx)``.
        """
        n_c = self._channels(projections, self.proj_shape, "projections")
        c = 1 if n_c is None else n_c
        flat = projections.reshape(c, -1)
        if self._matrix is not None:
            out = _sparse_apply(self._matrix[1], flat).view(c, *self.vol_geom.shape)
            return out[0] if n_c is None else out
        acc: dict[int, torch.Tensor] = {}
        zero = torch.zeros((), dtype=torch.float32, device=projections.device)
        with torch.no_grad():
            for chunk, grid in self._iter_chunks():
                perm, _, _ = _AXIS_LAYOUT[chunk.axis]
                shape_a = tuple(self.vol_geom.shape[i] for i in perm)  # (n_a, H, W)
                if chunk.axis not in acc:
                    acc[chunk.axis] = torch.zeros(
                        (shape_a[0], c, *shape_a[1:]), dtype=torch.float32, device=projections.device
                    )
                weights = flat[:, chunk.rays] * chunk.step  # (C, R)
                grad_out = weights.view(1, c, -1, 1).expand(chunk.n_k, c, weights.shape[1], 1)
                dummy = zero.expand(chunk.n_k, c, *shape_a[1:])
                # Transpose of grid_sample w.r.t. its input (bilinear=0, zeros=0, align_corners=False).
                grad_in, _ = torch.ops.aten.grid_sampler_2d_backward(grad_out, dummy, grid, 0, 0, False, [True, False])
                acc[chunk.axis][chunk.k0 : chunk.k0 + chunk.n_k] += grad_in
            out = torch.zeros(
                (c, *self.vol_geom.shape), dtype=torch.float32, device=projections.device
            )  # (C, nz, ny, nx)
            for a, vol_a in acc.items():  # (n_a, C, H, W) -> (C, n_a, H, W) -> (C, z, y, x)
                out += vol_a.transpose(0, 1).permute(0, *(1 + i for i in _AXIS_UNPERMUTE[a]))
        return out[0] if n_c is None else out

    __call__ = forward


def _sparse_apply(matrix: sparse.csr_matrix, x: torch.Tensor) -> torch.Tensor:
    """``matrix @ x`` per channel: ``x`` ``(C, N)`` float32 CPU tensor -> ``(C, M)`` float32."""
    xs = x.detach().numpy()
    out = matrix @ (xs[0] if xs.shape[0] == 1 else xs.T)  # (M,) or (M, C)
    return torch.from_numpy(np.ascontiguousarray(out.reshape(matrix.shape[0], -1).T))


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
