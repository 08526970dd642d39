"""``ctgym run``: one acquisition episode with a policy, and everything it produced on disk.

Outputs in ``out_dir`` (written into a temporary sibling folder and renamed at the end, so a
crash, Ctrl-C or SIGTERM leaves no half-written result). The output path is checked before the
episode starts: its parent must be a folder this process can write (or creatable under one),
and an existing ``out_dir`` is replaced only with ``force`` and only if it is a folder an earlier
``ctgym run`` wrote (it holds ``report.json``). Folders are created with the umask's mode.

| file | content |
| --- | --- |
| ``report.json`` | every pose (phase, pixel, direction, outcome, score, move and exposure s), totals (images acquired against the budget, and whether the policy stopped the scan with the stop action before it), quality of the final reconstruction |
| ``trajectory.png`` | Mollweide map of the dense sphere coloured by score, acquired poses marked |
| ``slices.png`` | three orthogonal slices of the final reconstruction |
| ``recon.npy`` | the final reconstruction, float32 ``(nz, ny, nx)``, 1/mm |
| ``geometry.npy`` | ASTRA ``cone_vec`` rows ``(V, 12)`` of the acquired views (calibrated, mm, sample frame) |
| ``joints.csv`` | the joint configuration of every acquired pose, for replay on a real arm |
| ``scores.fits`` | the dense score map (healpy; ``UNSEEN`` where no score is known) |
| ``episode.md``, ``episode.html`` | the report's tables (totals, quality, poses) and figures; the HTML one self-contained file, its figures embedded |
| ``episode.png`` | with ``render``: the score map with the acquired poses, the YZ slice of the final reconstruction and the arm at its final configuration, rendered once at the end (where MuJoCo has OpenGL, ``MUJOCO_GL=egl`` or ``osmesa``; otherwise the panel is left out, and the figure and ``report.json``'s ``render`` say why) |
"""

from __future__ import annotations

import csv
import json
import secrets
import shutil
import time
from pathlib import Path

import healpy as hp
import numpy as np

from ctgym.document import Block, Figure, Heading, Paragraph, Table, to_html, to_markdown
from ctgym.errors import ConfigError, RobotError
from ctgym.outdir import check_out_dir
from ctgym.process import sigterm_as_exit
from ctgym.sphere import Outcome

__all__ = ["figure_text", "run_episode"]


def _progress_bar(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="img", desc="acquiring", leave=False)


def run_episode(
    *,
    config="fast",
    policy: str = "inverse-power",
    sample: str = "paper-1",
    out_dir: str | Path = "runs/episode",
    seed: int = 0,
    force: bool = False,
    budget: int | None = None,
    progress: bool = True,
    render: bool = False,
) -> dict:
    """Run one episode through the environment with a baseline policy; write its outputs
    (``render``: ``episode.png`` too).

    Returns the report written to ``report.json``.
    """
    from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
    from ctgym.policies import build_policy, describe_policy, parse_policy

    out_dir = _check_run_out(out_dir, force)
    spec = parse_policy(policy)
    overrides = {**spec.overrides(), **({"acquisition.budget": budget} if budget is not None else {})}
    t0 = time.perf_counter()
    env = RoboticCTEnv(config=config, sample=sample, overrides=overrides, reward="quality")
    agent = build_policy(spec, config=env.config, seed=seed)
    played = describe_policy(agent, spec)
    obs, info = env.reset(seed=seed)
    agent.observe(info)
    session = env.session
    cfg = env.config
    bar = _progress_bar(progress, cfg.acquisition.budget)
    if bar is not None:
        bar.update(session.n_acquired)
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = agent.predict(obs, deterministic=spec.deterministic)
        before = session.n_acquired
        obs, _, terminated, truncated, info = env.step(int(action))
        agent.observe(info)
        if bar is not None:
            bar.update(session.n_acquired - before)
    if bar is not None:
        bar.close()
    loop_s = time.perf_counter() - t0

    volume, quality = session.evaluate_final(with_ssim=True)
    report = _report(session, cfg, played, seed, quality, loop_s, time.perf_counter() - t0, stopped=info["stopped"])
    arm_view = None
    if render:
        arm_view, why = _arm_view(session)
        report["render"] = {"arm_panel": arm_view is not None, "why": why}

    with sigterm_as_exit():
        _write_outputs(out_dir, force, session, report, volume, played["name"], arm_view)
    return report


def _arm_view(session) -> tuple[np.ndarray | None, str | None]:
    """``(image (h, w, 3) uint8, None)`` of the arm at its final configuration, or ``(None,
    why)`` where MuJoCo cannot render (no OpenGL backend)."""
    try:
        return session.robot.render(session.q, width=480, height=360), None
    except RobotError as exc:
        return None, str(exc)


def _check_run_out(out_dir, force: bool) -> Path:
    """``out_dir`` as a ``Path`` once it is known the outputs can be written there
    (``ctgym.outdir.check_out_dir``, the outputs written beside it and renamed).

    Raises:
        ConfigError: as ``check_out_dir``; an existing ``out_dir`` without ``force``, or one that
            is not a folder ``ctgym run`` wrote.
    """
    out_dir = check_out_dir(out_dir, beside=True)
    if out_dir.exists():
        if not force:
            raise ConfigError(f"output folder {str(out_dir)!r} exists; pass --force to replace it")
        if not (out_dir / "report.json").is_file():
            raise ConfigError(
                f"output folder {str(out_dir)!r} was not written by ctgym run (no report.json in it); --force "
                "replaces only such a folder"
            )
    return out_dir


def _write_outputs(out_dir: Path, force: bool, session, report: dict, volume, policy_name: str, arm_view) -> None:
    """Write every output into a hidden sibling folder, then rename it to ``out_dir``
    (``episode.png`` where ``report`` has a ``render`` entry, with ``arm_view`` if rendered)."""
    from ctgym.plots import episode_figure, slices_figure, trajectory_figure

    _check_run_out(out_dir, force)  # again: the episode took a while
    out_dir.parent.mkdir(parents=True, exist_ok=True)  # mkdir applies the umask
    tmp = out_dir.parent / f".{out_dir.name}.run.{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        (tmp / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False))
        np.save(tmp / "recon.npy", volume.detach().cpu().numpy().astype(np.float32))
        acquired = [a.final_geom for a in session.pool.items]
        np.save(tmp / "geometry.npy", np.concatenate([g.to_astra_vec() for g in acquired]))
        _write_joints(session, tmp / "joints.csv")
        hp.write_map(
            str(tmp / "scores.fits"),
            np.where(np.isfinite(session.dense.scores), session.dense.scores, hp.UNSEEN),
            nest=False,
            overwrite=True,
            dtype=np.float64,
        )
        trajectory_figure(session, tmp / "trajectory.png")
        slices_figure(
            volume, tmp / "slices.png", title=f"{session.sample.name}, {policy_name}, {session.n_acquired} images"
        )
        if "render" in report:
            why = report["render"]["why"]
            episode_figure(session, volume, tmp / "episode.png", arm_view, note=f"arm not shown: {why}" if why else "")
        blocks = _episode_blocks(report)
        (tmp / "episode.md").write_text(to_markdown(blocks))
        title = f"ctgym run: {report['sample']}, {report['policy']['name']}"
        (tmp / "episode.html").write_text(to_html(blocks, tmp, title=title))
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old.{secrets.token_hex(4)}")
            out_dir.rename(old)
            try:
                tmp.rename(out_dir)
            except BaseException:
                old.rename(out_dir)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _report(
    session, cfg, policy: dict, seed: int, quality: dict, loop_s: float, total_s: float, *, stopped: bool
) -> dict:
    poses = []
    for r in session.records:
        poses.append(
            {
                "phase": r.phase,
                "pixel": r.pixel,
                "dense_pixel": r.dense_pixel,
                "direction": list(r.direction),
                "outcome": Outcome(r.outcome).name.lower(),
                "roll_deg": None if r.roll_rad is None else float(np.degrees(r.roll_rad)),
                "score": r.score,
                "move_s": r.move_s,
                "exposure_s": r.exposure_s,
                "reprojection_px": r.reprojection_px,
            }
        )
    counts = {o.name.lower(): sum(1 for r in session.records if r.outcome == o) for o in Outcome if o}
    return {
        "config": cfg.name,
        "policy": policy,
        "sample": session.sample.name,
        "seed": seed,
        "totals": {
            "attempted": len(session.records),
            "acquired": session.n_acquired,
            "budget": cfg.acquisition.budget,
            "stopped": bool(stopped),  # the policy played the stop action (env.stop_action) before the budget
            "outcomes": counts,
            "measurement_time_s": session.measurement_time_s,
            "move_time_s": float(sum(r.move_s for r in session.records)),
            "wall_time_s": total_s,
            "loop_wall_time_s": loop_s,
            # voxels of the last segmentation: 0 means every score was 0 (the absorbers are not
            # resolved on the loop grid), so score-based policies chose like uniform ones
            "segmented_voxels": int(session.segmentation.n_voxels) if session.segmentation is not None else 0,
        },
        "quality": quality,
        "poses": poses,
    }


def figure_text(value) -> str:
    """A quality figure as text: 4 significant digits, or n/a where it is missing."""
    return "n/a" if value is None else f"{value:.4g}"


def _episode_blocks(report: dict) -> list[Block]:
    """The episode's report (what ``report.json`` holds) as document blocks: its totals, quality
    and poses as tables, its figures (``episode.png`` where it was rendered)."""
    totals, quality, policy = report["totals"], report["quality"], report["policy"]
    params = ", ".join(f"{k}={v}" for k, v in policy["params"].items())
    outcomes = totals["outcomes"]
    blocks: list[Block] = [
        Heading(f"ctgym run: {report['sample']}, `{policy['name']}`", 1),
        Paragraph(
            f"Config `{report['config']}`, sample {report['sample']}, policy `{policy['name']}` "
            f"(`{policy['class']}`{', ' + params if params else ''}), seed {report['seed']}."
        ),
        Heading("Figures"),
    ]
    if "render" in report:
        blocks.append(Figure("the episode: score map, final reconstruction, arm", "episode.png"))
        if report["render"]["why"]:
            blocks.append(Paragraph(f"The arm is not shown: {report['render']['why']}"))
    blocks += [
        Figure("Mollweide map of the dense sphere coloured by score, acquired poses marked", "trajectory.png"),
        Figure("three orthogonal slices of the final reconstruction", "slices.png"),
        Heading("Totals"),
        Table(
            ("quantity", "value"),
            (
                ("poses attempted", str(totals["attempted"])),
                ("images acquired", f"{totals['acquired']} of a budget of {totals['budget']}"),
                ("stopped by the policy", "yes" if totals["stopped"] else "no"),
                *((f"outcome: {name}", str(n)) for name, n in outcomes.items() if name != "acquired"),
                ("measurement time, min", figure_text(totals["measurement_time_s"] / 60)),
                ("move time, s", figure_text(totals["move_time_s"])),
                ("wall time, s", figure_text(totals["wall_time_s"])),
                ("loop wall time, s", figure_text(totals["loop_wall_time_s"])),
                ("segmented voxels (last loop segmentation)", str(totals["segmented_voxels"])),
            ),
        ),
        Heading("Quality of the final reconstruction"),
        Table(
            ("figure", "value"),
            tuple(
                (
                    name,
                    figure_text(value) if value is not None else f"n/a: {quality['missing'].get(name, 'not computed')}",
                )
                for name, value in quality.items()
                if name != "missing"
            ),
        ),
    ]
    rows = tuple(
        (
            str(i),
            p["phase"],
            str(p["pixel"]),
            p["outcome"],
            figure_text(p["roll_deg"]),
            figure_text(p["score"]),
            figure_text(p["move_s"]),
            figure_text(p["exposure_s"]),
            figure_text(p["reprojection_px"]),
        )
        for i, p in enumerate(report["poses"])
    )
    header = ("#", "phase", "pixel", "outcome", "roll, deg", "score", "move, s", "exposure, s", "reprojection, px")
    return [*blocks, Heading("Poses"), Table(header, rows)]


def _write_joints(session, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["pool_index", "phase", "pixel", "roll_deg"] + [f"q{i}" for i in range(1, 8)])
        for r in session.records:
            if r.pool_index is not None:
                writer.writerow(
                    [r.pool_index, r.phase, r.pixel, f"{np.degrees(r.roll_rad):.6f}"] + [f"{q:.8f}" for q in r.q]
                )
