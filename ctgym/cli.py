"""The ``ctgym`` command.

Subcommands import what they need lazily, so ``ctgym --help`` stays fast. Every error ctgym
raises on purpose (``CtGymError``) and every bad argument prints one line and exits with 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from ctgym.errors import CtGymError

MAX_NSIDE = 256  # as ctgym.robot.reachability.MAX_NSIDE (not imported: --help stays fast)

__all__ = ["build_parser", "main"]


def _int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in ``[low, high]``; argparse names the option in its message."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            allowed = f"between {low} and {high}" if high is not None else f">= {low}"
            raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def _cmd_samples(args: argparse.Namespace) -> int:
    import numpy as np

    from ctgym import samples

    if args.materials:
        print(f"{'material':<14}{'density g/cm3':>14}{'mu @45 keV 1/mm':>18}  description")
        for m in samples.list_materials():
            print(f"{m.name:<14}{m.density_g_cm3:>14.3f}{m.mu_per_mm:>18.4f}  {m.description}")
        return 0
    print(f"{'sample':<10}{'sample size x, y, z (mm)':>28}  materials (absorbers *)")
    for name in samples.list_samples():
        s = samples.get_sample(name)
        bounds = np.array([p.shape.bounds() for p in s.parts])  # (parts, 2, 3) lo, hi
        size = bounds[:, 1].max(0) - bounds[:, 0].min(0)
        mats = [m + ("*" if m in s.absorber_materials else "") for m in s.materials if m != "air"]
        print(f"{name:<10}{' x '.join(f'{v:.1f}' for v in size):>28}  {', '.join(mats)}")
    return 0


def _cmd_reachability(args: argparse.Namespace) -> int:
    from ctgym.config import load_config
    from ctgym.robot.reachability import write_reachability

    cfg = load_config(args.config)
    summary = write_reachability(cfg, args.nside, Path(args.out))
    print(json.dumps(summary, indent=2, default=str))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from ctgym.run import run_episode

    report = run_episode(
        config=args.config,
        policy=args.policy,
        sample=args.sample,
        out_dir=args.out,
        seed=args.seed,
        force=args.force,
        budget=args.budget,
        progress=not args.quiet,
    )
    totals = report["totals"]
    print(
        f"acquired {totals['acquired']} images ({totals['attempted']} poses attempted) in "
        f"{totals['measurement_time_s'] / 60:.1f} min of measurement time; "
        f"RMSE sample {report['quality']['rmse_sample']:.4g} 1/mm, "
        f"absorber shell {report['quality']['rmse_absorber_shell']:.4g} 1/mm -> {args.out}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ctgym",
        description="Robotic X-ray CT pose selection: simulate acquisitions, run policies, benchmark.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("samples", help="list the built-in samples (or materials)")
    p.add_argument("--materials", action="store_true", help="list the material table instead")
    p.set_defaults(func=_cmd_samples)

    p = sub.add_parser("run", help="run one acquisition episode and write its report")
    p.add_argument("--config", default="fast", help="built-in config name or YAML path (default: fast)")
    p.add_argument("--policy", default="inverse-power", help="policy name (default: inverse-power)")
    p.add_argument("--sample", default="paper-1", help="built-in sample name or a sample file (default: paper-1)")
    p.add_argument("--out", default="runs/episode", help="output folder (default: runs/episode)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="episode seed, >= 0 (default: 0)")
    p.add_argument(
        "--budget", type=_int_at_least(1), default=None, help="override the acquisition budget (images, >= 1)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("reachability", help="compute the arm's reachability map on a HEALPix sphere")
    p.add_argument("--config", default="fast", help="built-in config name or YAML path (default: fast)")
    p.add_argument(
        "--nside",
        type=_int_at_least(1, MAX_NSIDE),
        default=19,
        help=f"HEALPix Nside, 1 to {MAX_NSIDE} (default: 19)",
    )
    p.add_argument("--out", default="runs/reachability", help="output folder")
    p.set_defaults(func=_cmd_reachability)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 0
    try:
        return func(args)
    except CtGymError as exc:
        print(f"ctgym: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ctgym: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
