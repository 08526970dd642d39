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


def _cmd_robot_table(args: argparse.Namespace) -> int:
    from ctgym.dataset_build import store_pose_table

    summary = store_pose_table(args.config, Path(args.out) if args.out is not None else None)
    print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from ctgym.run import figure_text, run_episode

    report = run_episode(
        config=args.config,
        policy=args.policy,
        sample=args.sample,
        out_dir=args.out,
        seed=args.seed,
        force=args.force,
        budget=args.budget,
        progress=not args.quiet,
        render=args.render,
    )
    totals = report["totals"]
    print(
        f"acquired {totals['acquired']} images ({totals['attempted']} poses attempted"
        f"{'; the policy stopped the scan' if totals['stopped'] else ''}) in "
        f"{totals['measurement_time_s'] / 60:.1f} min of measurement time; "
        f"quality_ref {figure_text(report['quality']['quality_ref'])} (against the ideal-data reference), "
        f"RMSE {figure_text(report['quality']['rmse'])} 1/mm, "
        f"streak {figure_text(report['quality']['streak'])} 1/mm (absorbers excluded) -> {args.out}"
    )
    if report.get("render", {}).get("why"):
        print(f"note: episode.png has no arm panel: {report['render']['why']}")
    if totals["segmented_voxels"] == 0:
        print(
            "note: the segmentation of the loop reconstruction stayed empty (no voxel above its threshold), so "
            "every score was 0 and the poses were chosen as by a uniform policy; absorbers thinner than a loop "
            "voxel (recon.extent_mm / recon.loop_shape) are not segmented"
        )
    return 0


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _budget(text: str):
    from ctgym.benchmark import WHOLE_SPHERE_BUDGET

    if text == WHOLE_SPHERE_BUDGET:
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or {WHOLE_SPHERE_BUDGET!r}, got {text!r}")
    return value


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from ctgym.benchmark import parse_budget_curve, parse_sweep, run_benchmark

    sweep = parse_sweep(args.sweep) if args.sweep else None
    curve = parse_budget_curve(args.budget_curve) if args.budget_curve is not None else None
    if args.samples is None:
        samples = ["paper-1"] if sweep else ["paper-1", "paper-2"]
    else:  # given, even empty: an empty list is refused, never the default
        samples = _names(args.samples)
    summary = run_benchmark(
        config=args.config,
        policies=_names(args.policies),
        samples=samples,
        seeds=args.seeds,
        out_dir=args.out,
        budget=args.budget,
        sweep=sweep,
        metrics=None if args.metrics is None else _names(args.metrics),
        budget_curve=curve,
        workers=args.workers,
        executor=args.executor,
        ray_address=args.ray_address,
        progress=not args.quiet,
    )
    print(
        f"{summary['episodes']} episodes ({summary['ran']} run, {summary['skipped']} already finished) "
        f"in {summary['wall_s']:.0f} s -> {Path(args.out) / 'results.csv'}, {Path(args.out) / 'report.md'}, "
        f"{Path(args.out) / 'report.html'}"
    )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from ctgym.agents.train import TrainingStopped, train

    try:
        model = train(args.config, args.out, resume=args.resume, force=args.force, progress=not args.quiet)
    except TrainingStopped as exc:
        print(f"ctgym: {exc}", file=sys.stderr)
        return exc.exit_status
    out = Path(args.out)
    summary = json.loads((out / "summary.json").read_text())
    best = summary["best_val_mean_reward"]
    print(
        f"trained {summary['algorithm']} to {model.num_timesteps} steps in {summary['wall_s'] / 60:.1f} min"
        + (f"; best validation return {best:.4g}" if best is not None else "")
        + f" -> {out / 'model.zip'}"
    )
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from ctgym.agents.tune import tune

    document = tune(args.config, args.out, address=args.ray_address, verbose=0 if args.quiet else 1)
    counts = {}
    for row in document["trials"]:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    best = next((r for r in document["trials"] if r["trial"] == document["best_trial"]), None)
    print(
        f"{len(document['trials'])} trials ({', '.join(f'{n} {s}' for s, n in counts.items())})"
        + (
            f"; best validation return {best['best_validation_return']:.4g} by trial {best['trial']} "
            f"({Path(args.out) / best['run_folder']})"
            if best is not None
            else ""
        )
        + f" -> {Path(args.out) / 'results.csv'}"
        + ("; rerun the same command to continue the unfinished" if counts.get("unfinished") else "")
    )
    return 0


def _cmd_dataset_build(args: argparse.Namespace) -> int:
    from ctgym.dataset_build import build_dataset

    summary = build_dataset(
        args.config, args.samples, args.out, episodes=args.episodes, seed=args.seed, progress=not args.quiet
    )
    print(
        f"{summary['built']} samples built, {summary['skipped']} already built; "
        f"{summary['entries']} measurements in {summary['folder']}"
    )
    return 0


def _version() -> str:
    """The installed distribution's version, else (run from a checkout) ``ctgym.__version__``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ctgym")
    except PackageNotFoundError:
        import ctgym

        return ctgym.__version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ctgym",
        description="Robotic X-ray CT pose selection: simulate acquisitions, run policies, benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("samples", help="list the built-in samples (or materials)")
    p.add_argument("--materials", action="store_true", help="list the material table instead")
    p.set_defaults(func=_cmd_samples)

    p = sub.add_parser("run", help="run one acquisition episode and write its report")
    p.add_argument("--config", default="fast", help="built-in config name or YAML path (default: fast)")
    p.add_argument(
        "--policy",
        default="inverse-power",
        help="policy: inverse-power[:r=DEG:s=S], max-absorption[:r=DEG:s=S], whole-sphere[:nside=N], random, "
        "circular[:n_views=N:tilt_deg=T], greedy, or ppo:PATH (a trained agent); default: inverse-power",
    )
    p.add_argument("--sample", default="paper-1", help="built-in sample name or a sample file (default: paper-1)")
    p.add_argument("--out", default="runs/episode", help="output folder (default: runs/episode)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="episode seed, >= 0 (default: 0)")
    p.add_argument(
        "--budget", type=_int_at_least(1), default=None, help="override the acquisition budget (images, >= 1)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--render",
        action="store_true",
        help="also save episode.png: score map, final reconstruction and the arm (the arm needs MUJOCO_GL=egl "
        "or osmesa)",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("benchmark", help="compare policies over samples and seeds on equal terms")
    p.add_argument("--config", default="fast", help="built-in config name or YAML path (default: fast)")
    p.add_argument(
        "--policies",
        default="inverse-power,whole-sphere,random",
        help="comma-separated policy specs, as --policy of run (default: inverse-power,whole-sphere,random)",
    )
    p.add_argument(
        "--samples",
        default=None,
        help="comma-separated sample names or sets, a set standing for its members, e.g. random:test:0-19 "
        "(default: paper-1,paper-2)",
    )
    p.add_argument("--seeds", type=int, default=1, help="episodes per policy and sample, seeds 0..N-1 (default: 1)")
    p.add_argument("--out", default="runs/benchmark", help="output folder; rerun with the same arguments to resume")
    p.add_argument(
        "--budget",
        type=_budget,
        default=None,
        help="images per episode (scout included): N, or whole-sphere (what the whole-sphere tour acquires "
        "on each sample and seed); default: the config's acquisition budget",
    )
    p.add_argument(
        "--sweep",
        nargs="+",
        metavar="KEY=LIST",
        default=None,
        help="inverse-power hyperparameter grid, e.g. r=5,10,15 s=5,10,20 (replaces --policies; sample paper-1)",
    )
    p.add_argument(
        "--budget-curve",
        default=None,
        metavar="N,N,...",
        help="image counts (scout included, ascending, at most the budget), e.g. 60,90,120: each episode also "
        "reports the final figures of its first N images as <metric>@<N>",
    )
    p.add_argument(
        "--metrics",
        default=None,
        help="comma-separated metrics for the report's tables, <metric>@<N> for a budget of the curve "
        "(default: all, and the *_ref ones at each budget of the curve)",
    )
    p.add_argument("--workers", type=int, default=None, help="parallel episodes (default: the CPUs available)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local processes or Ray tasks")
    p.add_argument("--ray-address", default=None, help="address of a running Ray cluster (default: start one here)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_benchmark)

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

    p = sub.add_parser(
        "robot-table", help="build the arm's pose table (one IK solution per sphere pixel and roll) of a config"
    )
    p.add_argument("--config", default="fast", help="built-in config name or YAML path (default: fast)")
    p.add_argument(
        "--out",
        default=None,
        help="measurement data set folder to keep it in, where episodes reading the data set find it "
        "(default: the cache, $CTGYM_CACHE/robot-table)",
    )
    p.set_defaults(func=_cmd_robot_table)

    p = sub.add_parser("train", help="train an SB3 agent (MaskablePPO, PPO or DQN) from a training YAML")
    p.add_argument("--config", required=True, help="training YAML path or built-in name (configs/train/*.yaml)")
    p.add_argument("--out", required=True, help="output folder, e.g. runs/train/NAME")
    p.add_argument(
        "--resume",
        default=None,
        help="checkpoint .zip of a run to continue (keeps the step count; what may change: docs/configs.md)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("tune", help="a hyperparameter study on Ray Tune: each trial a ctgym train run, ASHA stopping")
    p.add_argument("--config", required=True, help="tune YAML path or built-in name (configs/tune/*.yaml)")
    p.add_argument(
        "--out", required=True, help="study folder, e.g. runs/tune/NAME; rerun the same study on it to continue"
    )
    p.add_argument(
        "--ray-address", default=None, help="address of a running Ray cluster (default: start a local instance here)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("dataset", help="measurement data sets: images simulated once, served to training")
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    b = dsub.add_parser("build", help="simulate a set of samples' measurements into DIR (resumable)")
    b.add_argument("--config", default="fast", help="env config name or YAML path (default: fast)")
    b.add_argument("--samples", default="random:train:0-63", help="sample set or name (default: random:train:0-63)")
    b.add_argument("--out", required=True, help="data set folder (shared by configs; built samples are skipped)")
    b.add_argument(
        "--episodes", type=_int_at_least(1), default=1, help="random-pose episodes per sample, >= 1 (default: 1)"
    )
    b.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of the first episode, >= 0 (default: 0)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_dataset_build)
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
