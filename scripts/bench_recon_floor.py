"""The reconstruction floor: final-grid quality of ideal scans, per Tikhonov weight.

    python scripts/bench_recon_floor.py --config fast --samples random:1000 --views 120 \\
        --tikhonov 1e-2,1e-3,1e-4 [--no-noise] [--set physics.polychromatic=false] [--json]

Each sample is scanned without the robot (true geometry, no calibration, no reachability
limit) from ``--views`` directions: every pixel of the HEALPix sphere of Nside ``--nside``
(``--views 0``, the whole sphere) or that many of them drawn at random, each with a random
roll. The images are simulated once with the config's physics (``--no-noise`` switches photon
noise off) and reconstructed on the final grid with the config's CG iterations for each
weight. The table gives the figures of ``ctgym.metrics`` (headline ``quality``, ``rmse``,
``streak``) so the weight is chosen on procedural samples (``random:SEED``, never the paper's
test samples) and the floor it leaves is shown on the whole sphere.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def _sample(spec: str):
    from ctgym.samples import get_sample, random_sample

    if spec.startswith("random:"):
        seed = int(spec.split(":", 1)[1])
        return random_sample(np.random.default_rng(seed), name=spec)
    return get_sample(spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="fast")
    parser.add_argument("--samples", default="random:1000", help="comma-separated: paper-1, random:SEED, ...")
    parser.add_argument("--nside", type=int, default=None, help="HEALPix Nside of the directions (default loop_nside)")
    parser.add_argument("--views", type=int, default=0, help="random directions of the sphere; 0: all of them")
    parser.add_argument("--tikhonov", default="1e-2,1e-3,1e-4", help="comma-separated weights")
    parser.add_argument("--no-noise", action="store_true")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (YAML value)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    import healpy as hp
    import yaml

    from ctgym.config import load_config
    from ctgym.ct.physics import bin_measurement, ground_truth_volume, simulate
    from ctgym.ct.reconstruct import reconstruct
    from ctgym.geometry import ConeBeamGeometry, rotation_from_direction
    from ctgym.metrics import reconstruction_quality

    overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.no_noise:
        overrides["physics.noise"] = False
    cfg = load_config(args.config, overrides)
    scanner = cfg.scanner.setup()
    grid = cfg.recon.final_geometry()
    nside = args.nside or cfg.sphere.loop_nside
    weights = [float(w) for w in args.tikhonov.split(",")]
    rows = []
    for spec in args.samples.split(","):
        sample = _sample(spec.strip())
        rng = np.random.default_rng(args.seed)
        pixels = np.arange(hp.nside2npix(nside))
        if args.views:
            pixels = np.sort(rng.choice(pixels, size=min(args.views, pixels.size), replace=False))
        directions = np.stack(hp.pix2vec(nside, pixels, nest=False), axis=1)
        t0 = time.perf_counter()
        images, weights_w, geoms = [], [], []
        for d in directions:
            rot = rotation_from_direction(d, rng.uniform(0, 2 * np.pi))
            m = bin_measurement(
                simulate(sample, scanner.geometry(rot, np.zeros(3), binning=1), cfg, rng), scanner.binning
            )
            images.append(m.projections[0])
            weights_w.append((m.counts[0] / m.flat).clamp_min(0).float())
            geoms.append(scanner.geometry(rot, np.zeros(3)))
        simulate_s = time.perf_counter() - t0
        images, weights_w = torch.stack(images), torch.stack(weights_w)
        geom = ConeBeamGeometry.concatenate(geoms)
        truth = ground_truth_volume(sample, grid, cfg.physics)
        for w in weights:
            t0 = time.perf_counter()
            volume = reconstruct(
                images,
                grid,
                geom,
                iterations=cfg.recon.iterations,
                method=cfg.recon.method,
                tikhonov=w,
                weights=weights_w if cfg.recon.weighted else None,
            )
            q = reconstruction_quality(volume, truth, sample, grid)
            rows.append(
                {
                    "sample": sample.name,
                    "views": len(directions),
                    "noise": cfg.physics.noise,
                    "tikhonov": w,
                    "quality": q["quality"],
                    "rmse": q["rmse"],
                    "streak": q["streak"],
                    "rmse_all": q["rmse_all"],
                    "simulate_s": simulate_s,
                    "reconstruct_s": time.perf_counter() - t0,
                }
            )
            if not args.json:
                r = rows[-1]
                print(
                    f"{r['sample']:>12} {r['views']:5d} views noise={r['noise']!s:5} tikhonov {w:8.1e}: "
                    f"quality {r['quality']:.4f}  rmse {r['rmse']:.5f}  streak {r['streak']:.5f}  "
                    f"rmse_all {r['rmse_all']:.5f}  ({r['reconstruct_s']:.0f} s)",
                    flush=True,
                )
    if args.json:
        print(json.dumps({"config": cfg.name, "rows": rows}, indent=2, allow_nan=False))


if __name__ == "__main__":
    main()
