"""``report.md``, ``report.html`` and the figures of a benchmark, from its episode records.

Per policy and sample: the mean over seeds and its 95 % interval (Student's t over the seeds;
none with one seed). Per sample, the paper's table: rows the figures (the line profiles' gradient
magnitude first), columns the trajectories, every column but the whole sphere's with its
percentage over the whole sphere. Over several samples, each policy's change against the sampler,
paired by sample, as a table and as a figure with its intervals. The anytime section: the loop
reconstruction's ``quality_ref`` against measurement time per policy (``ctgym.benchmark.anytime``),
its time-averaged value and its value at the sampler's mean measurement time, paired as above.

The report is built once as blocks (``ctgym.document``) and written as Markdown and as one
self-contained HTML page, so the two hold the same tables and figures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ctgym.benchmark.store import read_volume, write_atomic
from ctgym.document import Block, Bullets, Figure, Heading, Paragraph, Table, to_html, to_markdown

__all__ = ["interval", "write_report"]


def interval(values: Sequence[float]) -> tuple[float, float | None]:
    """``(mean, half width of the 95 % t-interval)``; the half width is ``None`` for one value."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean())
    if v.size < 2:
        return mean, None
    return mean, float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _num(x: float) -> str:
    return f"{x:.4g}"


def _cell(values: list[float], n: int) -> str:
    if not values:
        return "n/a"
    mean, half = interval(values)
    text = _num(mean) if half is None else f"{_num(mean)} [{_num(mean - half)}, {_num(mean + half)}]"
    return text if len(values) == n else f"{text} ({len(values)} of {n})"


def _values(records, metric) -> list[float]:
    return [r["metrics"][metric] for r in records if r["metrics"].get(metric) is not None]


def _first_named(policies: Sequence[str], name: str) -> str | None:
    """The first spec of ``policies`` that plays the registered baseline ``name``."""
    from ctgym.policies import parse_policy

    return next((p for p in policies if parse_policy(p).name == name), None)


def _header(policies) -> tuple[str, ...]:
    return ("figure", *(f"`{p}`" for p in policies))


def _paper_table(policies, by, sample, metrics) -> Table:
    reference = _first_named(policies, "whole-sphere")
    rows = []
    for m in metrics:
        cells = []
        ref = _values(by.get((reference, sample), []), m) if reference else []
        for p in policies:
            recs = by.get((p, sample), [])
            cell = _cell(_values(recs, m), len(recs))
            vals = _values(recs, m)
            if p != reference and ref and vals and np.mean(ref) != 0:
                cell += f" ({(np.mean(vals) / np.mean(ref) - 1) * 100:+.1f} %)"
            cells.append(cell)
        rows.append((m, *cells))
    return Table(_header(policies), tuple(rows))


def _per_sample(by, policy, samples, figure) -> dict[str, float]:
    """Each sample's mean of ``figure`` (a metric, ``measurement_time_min`` or ``episode_return``) for ``policy``."""
    out = {}
    for s in samples:
        recs = by.get((policy, s), [])
        if figure == "measurement_time_min":
            vals = [r["measurement_time_s"] / 60 for r in recs]
        elif figure == "episode_return":
            vals = [r["episode_return"] for r in recs if r.get("episode_return") is not None]
        else:
            vals = _values(recs, figure)
        if vals:
            out[s] = float(np.mean(vals))
    return out


def _sampler_reference(policies) -> str:
    """The policy the samples table pairs against: the paper's sampler, else the whole sphere, else the first."""
    return _first_named(policies, "inverse-power") or _first_named(policies, "whole-sphere") or policies[0]


def _paired_change(by, policy, reference, samples, figure) -> tuple[float, float | None] | None:
    """``policy``'s change against ``reference`` on ``figure``, paired by sample: ``(mean,
    half width of the 95 % interval)`` of each sample's ratio of means minus 1 (fractions; the
    half width ``None`` with one sample), or ``None`` where no sample pairs."""
    ref = _per_sample(by, reference, samples, figure)
    mine = _per_sample(by, policy, samples, figure)
    paired = [mine[s] / ref[s] - 1 for s in mine if s in ref and ref[s] != 0]
    return interval(paired) if paired else None


def _paired_changes(policies, by, samples, metrics) -> dict[str, dict[str, tuple[float, float | None]]]:
    """``{figure: {policy: (mean, half width)}}``: every policy's change but the reference's on
    each figure of the samples table (fractions, 0.1 is +10 %), as :func:`_paired_change`."""
    reference = _sampler_reference(policies)
    out: dict[str, dict[str, tuple[float, float | None]]] = {}
    for m in [*metrics, "measurement_time_min", "episode_return"]:
        out[m] = {}
        for p in policies:
            change = _paired_change(by, p, reference, samples, m) if p != reference else None
            if change is not None:
                out[m][p] = change
    return out


def _samples_table(policies, by, samples, metrics, changes=None) -> list[Block]:
    """Figures over the samples: each sample counts once (its mean over seeds); beside each
    policy's mean, its change against the paper's sampler, paired by sample, with the 95 %
    interval over the samples (``changes``: :func:`_paired_changes`, computed if not given)."""
    reference = _sampler_reference(policies)
    changes = _paired_changes(policies, by, samples, metrics) if changes is None else changes
    intro = Paragraph(
        f"Each sample's mean over its seeds counts once; `[low, high]` is the 95 % interval over the "
        f"{len(samples)} samples. The change (in parentheses) is against `{reference}`, paired by sample: "
        "the mean of each sample's ratio minus 1, with its interval. `rmse_ref`'s ratio is that of the "
        "headline's error `1 - quality_ref` (one RMS(x_ref) divides both on a sample)."
    )
    return [intro, _change_table(policies, by, samples, changes)]


def _change_table(policies, by, samples, changes) -> Table:
    """Rows the figures of ``changes`` (:func:`_paired_changes`), columns the policies: each
    policy's mean over the samples with its interval and its paired change."""
    rows = []
    for m, by_policy in changes.items():
        cells = []
        for p in policies:
            cell = _cell(list(_per_sample(by, p, samples, m).values()), len(samples))
            if p in by_policy:
                mean, half = by_policy[p]
                cell += (
                    f" ({mean * 100:+.1f} %"
                    + ("" if half is None else f" [{(mean - half) * 100:+.1f}, {(mean + half) * 100:+.1f}]")
                    + ")"
                )
            cells.append(cell)
        rows.append((m, *cells))
    return Table(_header(policies), tuple(rows))


def _episodes_table(policies, samples, by) -> Table:
    header = (
        "policy",
        "sample",
        "episodes",
        "budget",
        "images acquired",
        "failures (unreachable / hardware / calibration)",
        "measurement time, min",
        "compute time, s",
    )
    rows = []
    for p in policies:
        for s in samples:
            recs = by.get((p, s), [])
            if not recs:
                continue
            budgets = sorted({r["budget"] for r in recs})
            budget = str(budgets[0]) if len(budgets) == 1 else f"{budgets[0]}-{budgets[-1]}"
            fails = " / ".join(_num(np.mean([r[k] for r in recs])) for k in _FAILURES)
            rows.append(
                (
                    f"`{p}`",
                    s,
                    str(len(recs)),
                    budget,
                    _cell([r["n_acquired"] for r in recs], len(recs)),
                    fails,
                    _cell([r["measurement_time_s"] / 60 for r in recs], len(recs)),
                    _num(np.mean([r["compute_time_s"] for r in recs])),
                )
            )
    return Table(header, tuple(rows))


_FAILURES = ("failures_unreachable", "failures_hardware", "failures_calibration")


def write_report(out_dir: Path, records: list[dict], tasks, manifest: dict, metrics: Sequence[str]) -> None:
    """Write ``report.md``, ``report.html`` and ``figures/`` for the records (in CSV order) of a benchmark."""
    from ctgym import plots
    from ctgym.config import load_config
    from ctgym.samples import get_sample

    out_dir = Path(out_dir)
    metrics = sorted(metrics, key=lambda m: not m.startswith("gradient_profile"))  # the paper's rows first
    figures = out_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    policies, samples = manifest["policies"], manifest["samples"]
    by: dict[tuple[str, str], list[dict]] = {}
    first: dict[tuple[str, str], tuple[dict, object]] = {}
    for record, task in zip(records, tasks, strict=True):
        by.setdefault((record["policy"], record["sample"]), []).append(record)
        first.setdefault((record["policy"], record["sample"]), (record, task))
    budget = manifest["budget"]
    budget_text = {None: "the config's acquisition budget", "whole-sphere": "what the whole-sphere tour acquires"}.get(
        budget, f"{budget} images"
    )
    blocks: list[Block] = [
        Heading("ctgym benchmark", 1),
        Paragraph(
            f"Config `{manifest['config']}` (hash {manifest['config_hash']}), samples {', '.join(samples)}, "
            f"{manifest['seeds']} seed(s) per policy and sample, budget: {budget_text} (scout scan included; "
            "every row's budget is in the episodes table and `results.csv`)."
        ),
        Paragraph(
            "Figures are means over seeds with their 95 % interval `[low, high]` (Student's t; none with one seed)."
        ),
        Heading("Episodes"),
        _episodes_table(policies, samples, by),
    ]
    if len(samples) > 1:
        changes = _paired_changes(policies, by, samples, metrics)
        blocks += [Heading("Over the samples"), *_samples_table(policies, by, samples, metrics, changes)]
        if any(changes.values()):
            reference = _sampler_reference(policies)
            plots.paired_changes_figure(
                changes,
                figures / "paired_changes.png",
                title=f"change against {reference}, paired by sample, over {len(samples)} samples",
            )
            blocks.append(Figure(f"changes against {reference}, paired by sample", "figures/paired_changes.png"))
    cfg = load_config(manifest["config"])
    vol_geom = cfg.recon.final_geometry()
    for s in samples:
        blocks += [Heading(s), _paper_table(policies, by, s, metrics)]
        entries = [(p, first[(p, s)][0]["trajectory"]) for p in policies if (p, s) in first]
        if entries:
            name = f"trajectories_{_slug(s)}.png"
            plots.trajectories_figure(entries, figures / name, title=f"{s}: acquired poses (seed {_seed(first, s)})")
            blocks.append(Figure(f"trajectories on {s}", f"figures/{name}"))
        volumes = []
        for p in policies:
            if (p, s) in first:
                vol = read_volume(out_dir, first[(p, s)][1])
                if vol is not None:
                    volumes.append((p, vol))
        if volumes:
            name = f"profiles_{_slug(s)}.png"
            plots.profiles_figure(volumes, get_sample(s), vol_geom, figures / name)
            blocks.append(Figure(f"slices and line profiles on {s}", f"figures/{name}"))
    blocks += _anytime_section(policies, by, samples, figures)
    if manifest.get("sweep"):
        blocks += _sweep_section(manifest["sweep"], policies, by, samples[0], metrics, figures, first)
    missing = [
        f"`{r['policy']}`, {r['sample']}, seed {r['seed']}: {', '.join(names)}: {why}"
        for r in records
        for why, names in _by_reason(r.get("metrics_missing", {})).items()
    ]
    if missing:
        blocks += [Heading("Figures that could not be computed"), Bullets(tuple(missing))]
    write_atomic(out_dir / "report.md", to_markdown(blocks))
    write_atomic(out_dir / "report.html", to_html(blocks, out_dir, title=f"ctgym benchmark: {manifest['config']}"))


def _by_reason(missing: dict) -> dict[str, list[str]]:
    """``{reason: [figure, ...]}`` of a record's missing figures, in their order (a figure and the
    same figure at each budget of the curve share one line)."""
    out: dict[str, list[str]] = {}
    for name, why in missing.items():
        out.setdefault(why, []).append(name)
    return out


AUC = "quality_ref_auc"
AT_TIME = "quality_ref_at_sampler_time"


def _anytime_section(policies, by, samples, figures) -> list[Block]:
    """The loop ``quality_ref`` against measurement time: the figure ``figures/anytime.png`` and a
    table of the time-averaged figure and the figure at the sampler's mean measurement time,
    paired against the sampler; episodes recorded without curve are left out, and said so."""
    from ctgym import plots
    from ctgym.benchmark import anytime

    curves = {id(r): anytime.curve(r) for recs in by.values() for r in recs}
    old = sum(1 for c in curves.values() if c is None)
    if not curves:
        return []
    heading = Heading("Quality against measurement time")
    note = (
        []
        if not old
        else [
            Paragraph(
                f"{old} episode record(s) hold no anytime curve (written before the benchmark recorded one, or "
                "without a finite loop figure) and are left out here; run them again (delete their files in "
                "`episodes/`) to include them."
            )
        ]
    )
    if old == len(curves):
        return [heading, *note]
    reference = _sampler_reference(policies)
    times = anytime.grid([c for c in curves.values() if c is not None])
    lines = {}
    for p in policies:
        mine = [curves[id(r)] for s in samples for r in by.get((p, s), []) if curves[id(r)] is not None]
        if mine:
            lines[p] = anytime.mean_band(mine, times)
    plots.anytime_figure(times, lines, figures / "anytime.png", title="loop quality_ref against measurement time")
    scored = _anytime_scored(by, curves, reference, samples)
    sparse = any(r["anytime"].get("update_every", 1) > 1 for recs in scored.values() for r in recs)
    return [
        heading,
        Paragraph(_anytime_text(reference, len(times), len(samples), sparse)),
        *note,
        Figure("loop quality_ref against measurement time", "figures/anytime.png"),
        _change_table(policies, scored, samples, _paired_changes(policies, scored, samples, [AUC, AT_TIME])),
    ]


def _anytime_scored(by, curves, reference, samples) -> dict[tuple[str, str], list[dict]]:
    """``by`` restricted to the records with a curve, each with ``AUC`` and ``AT_TIME`` among its
    metrics (``AT_TIME`` at ``reference``'s mean measurement time on the sample, ``None`` where
    ``reference`` has no episode there)."""
    from ctgym.benchmark import anytime

    at = {
        s: float(np.mean([r["measurement_time_s"] for r in by[(reference, s)]]))
        for s in samples
        if by.get((reference, s))
    }
    scored: dict[tuple[str, str], list[dict]] = {}
    for key, recs in by.items():
        for r in recs:
            c = curves[id(r)]
            if c is None:
                continue
            value = anytime.values_at(*c, at[r["sample"]]) if r["sample"] in at else np.nan
            extra = {AUC: anytime.normalised_auc(*c), AT_TIME: float(value) if np.isfinite(value) else None}
            scored.setdefault(key, []).append({**r, "metrics": {**r["metrics"], **extra}})
    return scored


def _anytime_text(reference: str, n_times: int, n_samples: int, sparse: bool) -> str:
    text = (
        "The loop reconstruction's `quality_ref` (against `x_ref` on the loop grid, the env's reward "
        "figure) after each update, against the measurement time when the update's last image was acquired: "
        "a step function, each update's figure held until the next and the last one's after the episode "
        "ends. The figure shows each policy's mean over its episodes, and the band from the lowest to the "
        f"highest episode, on {n_times} evenly spaced times from the latest scout scan's end to the "
        f"longest episode's end. `{AUC}` is the area under an episode's curve from its scout scan's end "
        "to its last update, divided by that span (the time-averaged loop `quality_ref`); "
        f"`{AT_TIME}` is the curve at `{reference}`'s mean measurement time on the sample (the last "
        "update's figure for an episode that ended sooner): policies compared at equal time, where the "
        "tables above compare them at equal images. Each sample's mean over its seeds counts once; "
        f"`[low, high]` is the 95 % interval over the {n_samples} samples; the change (in parentheses) is "
        f"against `{reference}`, paired by sample."
    )
    if sparse:
        text += (
            " With `env.update_every` K > 1 the loop reconstruction exists only at its updates, one per K "
            "images (and at the episode's end), so the curves have one point per update."
        )
    return text


def _seed(first, sample) -> int:
    return min(r["seed"] for (p, s), (r, _) in first.items() if s == sample)


def _slug(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9=.-]+", "_", text)


def _sweep_section(sweep, policies, by, sample, metrics, figures, first) -> list[Block]:
    from ctgym import plots

    rs, ss = sweep["r"], sweep["s"]
    grid = {}
    for p, (r, s) in zip(policies, [(r, s) for r in rs for s in ss], strict=True):
        if (p, sample) in first:
            grid[(r, s)] = first[(p, sample)][0]["trajectory"]
    name = "sweep.png"
    plots.sweep_figure(grid, rs, ss, figures / name, title=f"{sample}: inverse-power sampler, rows r (deg), columns s")
    rows = []
    for p, (r, s) in zip(policies, [(r, s) for r in rs for s in ss], strict=True):
        recs = by.get((p, sample), [])
        rows.append((f"{r:g}", f"{s:g}", *(_cell(_values(recs, m), len(recs)) for m in metrics)))
    return [
        Heading(f"Hyperparameter sweep on {sample}"),
        Table(("r (deg)", "s", *metrics), tuple(rows)),
        Figure("sweep", f"figures/{name}"),
    ]
