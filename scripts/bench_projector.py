"""Benchmark the Joseph projector pair against a plain 3D ray marcher and diffct's torch backend.

For each case (volume, detector, views) the three methods project the same smooth phantom
(Gaussian blobs, whose line integrals are known in closed form) from the same cone_vec views.
The table gives forward and back-projection throughput in rays per second, the forward
speed-up of ctgym over each reference, the relative L2 error of each method's projections
against the analytic line integrals ("at equal accuracy"), and each pair's adjoint mismatch
``|<Ax, y> - <x, A^T y>| / |<Ax, y>|``.

Usage::

    PYTHONPATH=$PWD python scripts/bench_projector.py            # CPU, 2 threads, table
    PYTHONPATH=$PWD python scripts/bench_projector.py --json     # one JSON object
    PYTHONPATH=$PWD python scripts/bench_projector.py --device cuda   # plus the paper-scale case

Timings are the best of ``--repeats`` runs (at least 2), the methods interleaved run by run
in one process, so that ratios are measured side by side on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from ctgym.ct.projector import Projector
from ctgym.geometry import ConeBeamGeometry, ScannerSetup, VolumeGeometry, rotation_from_direction

__all__ = ["DiffctProjector", "NaiveMarcher", "blob_phantom", "main", "spread_views"]

EXTENT_MM = 100.0
SOD_MM, SDD_MM = 300.0, 1200.0
FOV_MM = 108.0  # detector width seen at the isocentre, as in configs/fast.yaml


def spread_views(n_views: int, det: int, seed: int = 0) -> ConeBeamGeometry:
    """``n_views`` directions on a Fibonacci sphere, random rolls, a ``det x det`` detector."""
    rng = np.random.default_rng(seed)
    k = np.arange(n_views) + 0.5
    z = 1 - 2 * k / n_views
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)
    rolls = rng.uniform(0, 2 * np.pi, n_views)
    rots = np.stack([rotation_from_direction(d, r) for d, r in zip(dirs, rolls, strict=True)])
    pixel = FOV_MM * SDD_MM / SOD_MM / det
    return ScannerSetup(SOD_MM, SDD_MM, det, det, pixel).geometry(rots, np.zeros(3))


_BLOBS = [  # (centre x, y, z mm, sigma mm, amplitude 1/mm)
    ((8.0, -5.0, 4.0), 9.0, 0.02),
    ((-15.0, 12.0, -10.0), 6.0, 0.05),
    ((5.0, 18.0, 15.0), 5.0, 0.03),
    ((-10.0, -14.0, 12.0), 7.0, 0.015),
]


def blob_phantom(vol_geom: VolumeGeometry) -> torch.Tensor:
    """Sum of Gaussian blobs sampled at the voxel centres, ``(nz, ny, nx)`` float32."""
    c = vol_geom.centres_mm()
    vol = sum(a * np.exp(-((c - np.array(p)) ** 2).sum(-1) / (2 * s * s)) for p, s, a in _BLOBS)
    return torch.as_tensor(vol, dtype=torch.float32)


def blob_integrals(geom: ConeBeamGeometry) -> np.ndarray:
    """Analytic line integrals of the blobs (infinite lines; the blobs sit well inside), ``(V, rows, cols)``."""
    rows, cols = geom.det_shape
    cc, rr = np.meshgrid(np.arange(cols) - (cols - 1) / 2, np.arange(rows) - (rows - 1) / 2)
    pix = (
        geom.det[:, None, None]
        + cc[None, ..., None] * geom.u[:, None, None]
        + rr[None, ..., None] * geom.v[:, None, None]
    )
    d = pix - geom.src[:, None, None]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    out = np.zeros(pix.shape[:-1])
    for p, s, a in _BLOBS:
        w = np.asarray(p) - geom.src[:, None, None]
        b2 = (w**2).sum(-1) - ((w * d).sum(-1)) ** 2  # squared distance of the line from the centre
        out += a * s * np.sqrt(2 * np.pi) * np.exp(-b2 / (2 * s * s))
    return out


class NaiveMarcher:
    """Reference: march every ray in half-voxel steps through the volume's box, trilinear
    ``grid_sample`` in 3D, sum times the step. Its adjoint is autograd of the same code."""

    def __init__(self, vol_geom: VolumeGeometry, geom: ConeBeamGeometry, device, step_voxels=0.5, max_points=1 << 22):
        self.vol_geom, self.geom, self.device = vol_geom, geom, torch.device(device)
        rows, cols = geom.det_shape
        cc, rr = np.meshgrid(np.arange(cols) - (cols - 1) / 2, np.arange(rows) - (rows - 1) / 2)
        pix = (
            geom.det[:, None, None]
            + cc[None, ..., None] * geom.u[:, None, None]
            + rr[None, ..., None] * geom.v[:, None, None]
        )
        src = np.broadcast_to(geom.src[:, None, None], pix.shape).reshape(-1, 3)
        d = pix.reshape(-1, 3) - src
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        half = np.array([vol_geom.extent_mm[2], vol_geom.extent_mm[1], vol_geom.extent_mm[0]]) / 2  # (x, y, z)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - src) / d, (half - src) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        tmax = np.maximum(tmax, tmin)
        self.h = step_voxels * min(vol_geom.voxel_size)
        self.n_steps = int(np.ceil((tmax - tmin).max() / self.h))

        def to(a):
            return torch.as_tensor(a, dtype=torch.float32, device=self.device)

        self.src, self.d, self.tmin, self.tmax = to(src / half), to(d / half), to(tmin), to(tmax)
        self.per = max(1, max_points // self.n_steps)

    def _project(self, vol5: torch.Tensor) -> torch.Tensor:
        n = self.src.shape[0]
        j = (torch.arange(self.n_steps, device=self.device, dtype=torch.float32) + 0.5) * self.h  # (S,)
        out = []
        for lo in range(0, n, self.per):
            sl = slice(lo, min(n, lo + self.per))
            t = self.tmin[sl, None] + j[None]  # (R, S)
            pts = self.src[sl, None] + t[..., None] * self.d[sl, None]  # (R, S, 3) normalised (x, y, z)
            pts = pts.masked_fill((t > self.tmax[sl, None]).unsqueeze(-1), 4.0)
            s = F.grid_sample(vol5, pts[None, :, :, None], mode="bilinear", padding_mode="zeros", align_corners=False)
            out.append(s.view(-1, self.n_steps).sum(1) * self.h)  # (R,)
        return torch.cat(out).view(self.geom.n_views, *self.geom.det_shape)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._project(volume[None, None])

    def adjoint(self, projections: torch.Tensor) -> torch.Tensor:
        vol = torch.zeros((1, 1, *self.vol_geom.shape), device=self.device, requires_grad=True)
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(self._project(vol), vol, projections)
        return grad[0, 0]


class DiffctProjector:
    """diffct's portable torch backend on the same cone_vec views (its sinograms are (V, cols, rows))."""

    def __init__(self, vol_geom: VolumeGeometry, geom: ConeBeamGeometry, device):
        import diffct

        pu, pv = np.linalg.norm(geom.u, axis=1), np.linalg.norm(geom.v, axis=1)
        assert np.allclose(pu, pu[0]) and np.allclose(pv, pu[0]), "diffct here needs square, equal pixels"

        def to(a):
            return torch.tensor(a, dtype=torch.float32, device=device)

        traj = (to(geom.src), to(geom.det), to(geom.u / pu[:, None]), to(geom.v / pv[:, None]))
        rows, cols = geom.det_shape
        self.op = diffct.Projector(
            traj,
            vol_geom.shape,
            (cols, rows),
            beam="cone",
            detector_spacing=float(pu[0]),
            voxel_spacing=tuple(vol_geom.voxel_size),
            backend="torch",
        )

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.op.project(volume).transpose(1, 2).contiguous()

    def adjoint(self, projections: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.op.backproject(projections.transpose(1, 2).contiguous())


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _time_once(fn, arg, device):
    """``(seconds, result)`` of one call ``fn(arg)``."""
    _sync(device)
    t = time.perf_counter()
    out = fn(arg)
    _sync(device)
    return time.perf_counter() - t, out


def _best_time(fn, arg, repeats: int, device) -> float:
    fn(arg)
    return min(_time_once(fn, arg, device)[0] for _ in range(repeats))


def run_case(n: int, det: int, n_views: int, device, repeats: int, methods) -> dict:
    vol_geom = VolumeGeometry.cube(n, EXTENT_MM)
    geom = spread_views(n_views, det)
    phantom = blob_phantom(vol_geom).to(device)
    truth = torch.as_tensor(blob_integrals(geom), dtype=torch.float32, device=device)
    g = torch.Generator(device=device).manual_seed(0)
    x = torch.randn(vol_geom.shape, generator=g, device=device)
    y = torch.randn((n_views, det, det), generator=g, device=device)
    n_rays = n_views * det * det
    rows = {}
    ops = {
        "ctgym": lambda: Projector(vol_geom, geom, device),
        "naive": lambda: NaiveMarcher(vol_geom, geom, device),
        "diffct": lambda: DiffctProjector(vol_geom, geom, device),
    }
    built = {name: ops[name]() for name in methods}
    best = {name: [float("inf"), float("inf")] for name in methods}
    last = {}
    for _ in range(max(2, repeats)):  # interleaved, so that every method sees the same machine load
        for name, op in built.items():
            t_f, fwd = _time_once(op.forward, phantom, device)
            t_b, back = _time_once(op.adjoint, y, device)
            best[name] = [min(best[name][0], t_f), min(best[name][1], t_b)]
            last[name] = (fwd, back)
    for name, op in built.items():
        t_f, t_b = best[name]
        fwd, back = last[name]
        err = (torch.linalg.vector_norm(fwd - truth) / torch.linalg.vector_norm(truth)).item()
        lhs = (op.forward(x).double() * y.double()).sum()
        rhs = (x.double() * back.double()).sum()
        rows[name] = {
            "forward_s": t_f,
            "back_s": t_b,
            "forward_rays_per_s": n_rays / t_f,
            "back_rays_per_s": n_rays / t_b,
            "rel_error": err,
            "adjoint_mismatch": (abs(lhs - rhs) / abs(lhs)).item(),
        }
    case = {"volume": n, "detector": det, "views": n_views, "rays": n_rays, "methods": rows}
    if "ctgym" in rows:
        for ref in ("naive", "diffct"):
            if ref in rows:
                case[f"forward_vs_{ref}"] = rows[ref]["forward_s"] / rows["ctgym"]["forward_s"]
                case[f"back_vs_{ref}"] = rows[ref]["back_s"] / rows["ctgym"]["back_s"]
    return case


def run_paper_scale(device, repeats: int) -> dict:
    """288^3, 760 views of 288x288: one forward and one back projection of ctgym's pair."""
    vol_geom = VolumeGeometry.cube(288, EXTENT_MM)
    geom = spread_views(760, 288)
    t = time.perf_counter()
    op = Projector(vol_geom, geom, device)
    _sync(device)
    t_setup = time.perf_counter() - t
    phantom = blob_phantom(vol_geom).to(device)
    y = torch.ones((760, 288, 288), device=device)
    t_f = _best_time(op.forward, phantom, repeats, device)
    t_b = _best_time(op.adjoint, y, repeats, device)
    out = {
        "volume": 288,
        "detector": 288,
        "views": 760,
        "setup_s": t_setup,
        "forward_s": t_f,
        "back_s": t_b,
        "forward_rays_per_s": 760 * 288 * 288 / t_f,
        "back_rays_per_s": 760 * 288 * 288 / t_b,
    }
    if torch.device(device).type == "cuda":
        out["peak_gpu_mem_gb"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def _table(cases: list[dict]) -> str:
    head = (
        f"{'case':<22}{'method':<8}{'fwd rays/s':>12}{'back rays/s':>13}"
        f"{'fwd x':>8}{'back x':>8}{'rel err':>10}{'adj mism':>10}"
    )
    lines = [head, "-" * len(head)]
    for c in cases:
        label = f"{c['volume']}^3 {c['detector']}^2 {c['views']}v"
        ct = c["methods"].get("ctgym")
        for name, r in c["methods"].items():
            fx = ct["forward_s"] and r["forward_s"] / ct["forward_s"] if ct else float("nan")
            bx = r["back_s"] / ct["back_s"] if ct else float("nan")
            lines.append(
                f"{label:<22}{name:<8}{r['forward_rays_per_s']:>12.3g}{r['back_rays_per_s']:>13.3g}"
                f"{fx:>8.2f}{bx:>8.2f}{r['rel_error']:>10.2e}{r['adjoint_mismatch']:>10.1e}"
            )
            label = ""
    lines.append("fwd x / back x: that method's time over ctgym's (above 1: ctgym is faster).")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", help="torch device, 'cpu' or 'cuda'")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--small-only", action="store_true", help="only the 64^3 case")
    ap.add_argument("--methods", default="ctgym,naive,diffct", help="comma-separated subset")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("--device cuda given but CUDA is not available", file=sys.stderr)
        return 2
    methods = [m for m in args.methods.split(",") if m]
    cases = [run_case(64, 96, 10, device, args.repeats, methods)]
    if not args.small_only:
        cases.append(run_case(128, 192, 20, device, args.repeats, methods))
    paper = run_paper_scale(device, 1) if device.type == "cuda" else None
    if args.json:
        c = cases[0]
        out = {
            "device": str(device),
            "threads": args.threads,
            "forward_rays_per_s": c["methods"]["ctgym"]["forward_rays_per_s"],
            "back_rays_per_s": c["methods"]["ctgym"]["back_rays_per_s"],
            "forward_vs_naive": c.get("forward_vs_naive"),
            "forward_vs_diffct": c.get("forward_vs_diffct"),
            "cases": cases,
        }
        if paper:
            out["paper_scale"] = paper
        print(json.dumps(out, indent=1))
    else:
        print(f"device {device}, {args.threads} threads, best of {args.repeats}")
        print(_table(cases))
        if paper:
            print(
                f"paper scale 288^3, 760 views 288x288: set-up {paper['setup_s']:.2f} s, "
                f"forward {paper['forward_s']:.2f} s,"
                f" back {paper['back_s']:.2f} s, peak GPU memory {paper.get('peak_gpu_mem_gb', float('nan')):.1f} GB"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
