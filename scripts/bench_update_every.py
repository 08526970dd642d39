"""What ``env.update_every`` K changes in the final figures: benchmarks at K > 1 paired with K = 1.

    for k in 1 2 4; do
        ctgym benchmark --config CONFIG_K --policies inverse-power,random --samples random:val:0-7 \\
            --out runs/update-every/k$k
    done      # CONFIG_1 = fast, CONFIG_K = docs/results/update-every/fast-kK.yaml
    python scripts/bench_update_every.py runs/update-every/k1/results.csv \\
        2=runs/update-every/k2/results.csv 4=runs/update-every/k4/results.csv [--json]

The first ``results.csv`` is the K = 1 run, each further one ``K=PATH``. For every policy of the
K = 1 run and every K, paired by sample (each sample's mean over its seeds counts once; 95 %
Student-t intervals over the samples): the ratio of the final ``1 - quality_ref`` and of
``streak_ref`` (K over K = 1), and the differences of ``ssim_ref`` and of the measurement time.
A policy whose picks do not read the score map (``random``) must come out unchanged: its poses,
and so its images and final figures, do not depend on when the loop updates.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_signal import _figure, _fmt, _interval

RATIOS = ("error_ref", "streak_ref")
DIFFERENCES = {"ssim_ref": 4, "measurement_time_s": 1}  # name: decimals printed


def _rows(path: str) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def compare(base: list[dict], runs: dict[int, list[dict]]) -> list[dict]:
    """One row per (policy, K): the paired ratios and differences of K against K = 1."""
    out = []
    for policy in dict.fromkeys(r["policy"] for r in base):
        for k, rows in sorted(runs.items()):
            row: dict = {"policy": policy, "update_every": k}
            for name in (*RATIOS, *DIFFERENCES):
                mine, ref = _figure(rows, policy, name), _figure(base, policy, name)
                shared = [s for s in mine if s in ref]
                if name in RATIOS:
                    paired = [mine[s] / ref[s] for s in shared if ref[s] > 0]
                else:
                    paired = [mine[s] - ref[s] for s in shared]
                mean, half = _interval(paired) if paired else (None, None)
                row[name], row[f"{name}_ci"], row["samples"] = mean, half, len(paired)
            out.append(row)
    return out


def _difference(mean, half, digits: int) -> str:
    if mean is None:
        return "n/a"
    text = f"{mean:+.{digits}f}"
    return text if half is None else f"{text} [{mean - half:+.{digits}f}, {mean + half:+.{digits}f}]"


def _run_arg(text: str) -> tuple[int, str]:
    k, sep, path = text.partition("=")
    if not sep or not k.isdigit() or int(k) < 2:
        raise argparse.ArgumentTypeError(f"expected K=PATH with K >= 2, got {text!r}")
    return int(k), path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base", help="results.csv of the K = 1 benchmark")
    parser.add_argument("runs", nargs="+", type=_run_arg, metavar="K=PATH", help="results.csv of a K > 1 benchmark")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    table = compare(_rows(args.base), {k: _rows(path) for k, path in args.runs})
    if args.json:
        print(json.dumps(table, indent=2, allow_nan=False))
        return 0
    print(
        "| policy | K | samples | 1 - quality_ref, K / 1 | streak_ref, K / 1 | ssim_ref, K - 1 "
        "| measurement time, s, K - 1 |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in table:
        cells = [_fmt(r[n], r[f"{n}_ci"], pct=True) for n in RATIOS]
        cells += [_difference(r[n], r[f"{n}_ci"], digits) for n, digits in DIFFERENCES.items()]
        print(f"| `{r['policy']}` | {r['update_every']} | {r['samples']} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
