"""The fixed IK seeds of :class:`ctgym.robot.ik.PoseSolver` and how they are derived.

A seed is one arm configuration per holder-axis family (:data:`SEED_AXES`): the sample origin at
the isocentre, the holder axis (sample -> flange, the sample's ``-z``) along a given world
direction, joint 7 at 0 (the solver turns joint 7 per target, ``PoseSolver._align_q7``). That
is 5 equations in joints 1-6, so a family is a curve (a few branches) in joint space.
:func:`derive_seed_configuration` takes the collision-free point of it farthest from the joint
limits (largest smallest distance, rad, of joints 1-6 to their limits), which leaves the IK room
in every joint:

1. multi-start least squares (``scipy.optimize.least_squares`` inside the joint box, from
   ``n_starts`` uniform random starts drawn from the generator given) onto the family, keeping
   the collision-free solutions;
2. each refined by SLSQP to the nearest local maximum of the margin on the family, then, where
   one or two joints set the margin along a stretch of the family, to the point of that stretch
   nearest the middle of the joint ranges; rounded to 1e-4 rad (within 1 mm and 0.5 deg of the
   family, which ``tests/robot/test_ik.py`` checks);
3. the collision-free refined point with the largest margin; margins within 0.01 rad count as
   equal (mirror-image branches, joints 1, 3 and 5 negated, tie exactly), and then the one whose
   links 1-6 stay farthest from the tube head and the detector wins.

The table depends on the cell geometry, ``flange_to_sample_mm`` above all. It was derived for
the default cell (``configs/fast.yaml``: 253.4 mm flange to sample, a 150 mm holder stem) with
seed 0 and 400 starts per family::

    python -c "from ctgym.config import load_config; from ctgym.robot import build_scene; \\
    from ctgym.robot.seeds import *; print(seed_table(derive_seed_configurations(build_scene(load_config('fast')))))"

``tests/robot/test_seeds.py`` re-derives it (slow). Regenerate it when the default geometry
changes (what re-deriving changed last time: ``docs/robot.md``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ctgym.errors import RobotError

__all__ = ["SEED_AXES", "SEED_CONFIGURATIONS", "derive_seed_configuration", "derive_seed_configurations", "seed_table"]

SEED_AXES = {
    "above": (0.0, 0.0, 1.0),
    "side_above": (-0.7071, 0.0, 0.7071),
    "side": (-1.0, 0.0, 0.0),
    "side_below": (-0.7071, 0.0, -0.7071),
    "below": (0.0, 0.0, -1.0),
}
"""Holder axis (sample -> flange) of each seed family in the world (robot base) frame: the hand
above, beside (toward the robot base) and below the sample, and the diagonals between."""

SEED_CONFIGURATIONS = {
    # name: (holder axis in the world, q rad): derive_seed_configurations(default cell), seed 0.
    "above": (SEED_AXES["above"], (0.0, -0.0985, 0.0, -1.4757, 0.0, 1.3772, 0.0)),
    "side_above": (SEED_AXES["side_above"], (-0.9548, -1.1856, 0.5375, -2.4952, 0.9879, 2.0183, 0.0)),
    "side": (SEED_AXES["side"], (-0.2502, -1.2025, 0.3999, -2.9603, 2.7852, 2.8739, 0.0)),
    "side_below": (SEED_AXES["side_below"], (1.0156, -1.6255, -2.023, -2.937, 1.7424, 2.0389, 0.0)),
    "below": (SEED_AXES["below"], (0.8353, 1.1489, -0.6601, -2.0242, -1.6642, 0.5966, 0.0)),
}
"""Fixed IK seeds, one per holder-axis family, for the default cell geometry. They need not be
exact: they are starting points, refined by the IK for the actual target."""


_MARGIN_TIE_RAD = 0.01
"""Margins to the joint limits closer than this count as equal (the clearance decides)."""


def _margin(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.min(np.minimum(x - lo, hi - x)))


def derive_seed_configuration(scene, holder_axis, rng: np.random.Generator, n_starts: int = 400) -> np.ndarray:
    """The seed of one holder-axis family in ``scene`` (see the module docstring).

    Args:
        scene: a :class:`ctgym.robot.scene.Scene`.
        holder_axis: ``(3,)`` world direction from the sample toward the flange.
        rng: draws the least-squares starts.
        n_starts: number of random starts.

    Returns:
        ``(7,)`` joint angles, rad, rounded to 1e-4, joint 7 = 0.

    Raises:
        RobotError: no collision-free configuration of the family was found.
    """
    from scipy.optimize import least_squares  # only the derivation needs scipy, not the solver

    axis = np.asarray(holder_axis, dtype=float).reshape(3)
    axis = axis / np.linalg.norm(axis)
    data = mujoco.MjData(scene.model)
    lo, hi = scene.joint_limits[:6, 0], scene.joint_limits[:6, 1]
    iso = np.asarray(scene.params.isocentre_m)

    def residual(x: np.ndarray) -> np.ndarray:
        scene.kinematics(data, np.append(x, 0.0))
        pos = data.site_xpos[scene.sample_site]
        holder = -data.site_xmat[scene.sample_site].reshape(3, 3)[:, 2]
        return np.concatenate([(pos - iso) * 1000.0, (holder - axis) * 200.0])  # (6,) mm, mm at 0.2 m

    # Two unit vectors across the axis: position + these two components are 5 independent
    # equations, as SLSQP needs (the 6 of ``residual`` have a rank-5 Jacobian); they vanish for
    # the opposite axis too, so they are used only next to a least-squares solution.
    across = np.linalg.svd(axis[None])[2][1:]  # (2, 3)

    def equations(x: np.ndarray) -> np.ndarray:
        scene.kinematics(data, np.append(x, 0.0))
        pos = data.site_xpos[scene.sample_site]
        holder = -data.site_xmat[scene.sample_site].reshape(3, 3)[:, 2]
        return np.concatenate([(pos - iso) * 1000.0, across @ holder * 200.0])  # (5,)

    def clear(x: np.ndarray) -> bool:
        scene.kinematics(data, np.append(x, 0.0))
        return not scene.in_collision(data)

    # Clearance (tie-break): links 1-6 (those neither fixed nor rigid with the sample, which
    # sits at the isocentre in every seed) to the tube head, the detector and their stands.
    m = scene.model
    weld7 = m.body_weldid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link7")]
    links = [int(g) for g in scene.arm_geoms if m.body_weldid[m.geom_bodyid[g]] not in (0, weld7)]
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    scanner = [int(g) for g in scene.scene_geoms if g != table]
    fromto = np.zeros(6)

    def clearance(x: np.ndarray) -> float:
        scene.kinematics(data, np.append(x, 0.0))
        return min(mujoco.mj_geomDistance(m, data, s, g, 2.0, fromto) for s in scanner for g in links)

    found = []
    for _ in range(int(n_starts)):
        fit = least_squares(residual, rng.uniform(lo, hi), bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12)
        if np.linalg.norm(fit.fun) < 1e-6 and clear(fit.x):
            found.append(fit.x)
    if not found:
        raise RobotError(f"no collision-free configuration holds the sample at the isocentre with holder axis {axis}")
    refined = []
    for x0 in found:
        x = _refine(x0, lo, hi, residual, equations)
        if clear(x) and not any(np.max(np.abs(x - r)) < 1e-3 for r in refined):
            refined.append(x)
    if not refined:
        raise RobotError(f"the refined seeds for holder axis {axis} all collide")
    # Mirror-image branches (joints 1, 3, 5 negated) have the same margin when the target is
    # symmetric about the robot's xz plane; the scanner is not (tube head on one side, detector
    # on the other), so the clearance decides.
    top = max(_margin(x, lo, hi) for x in refined)
    best = max((x for x in refined if _margin(x, lo, hi) >= top - _MARGIN_TIE_RAD), key=clearance)
    return np.append(best, 0.0) + 0.0  # + 0.0: no negative zeros


def _refine(x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, residual, equations) -> np.ndarray:
    """From a point of the family to the nearest local maximum of its margin to the joint limits,
    then along the stretch of equal margin to the point nearest the middle of the ranges; rounded
    to 1e-4 rad. Falls back to the previous point when SLSQP fails."""
    from scipy.optimize import minimize

    mid = (lo + hi) / 2
    on_family = {"type": "eq", "fun": lambda z: equations(z[:6])}
    # Epigraph form: maximise t subject to equations(x) = 0 and t <= every distance to a limit.
    res = minimize(
        lambda z: -z[6],
        np.append(x0, _margin(x0, lo, hi)),
        method="SLSQP",
        constraints=[
            on_family,
            {"type": "ineq", "fun": lambda z: np.concatenate([z[:6] - lo - z[6], hi - z[:6] - z[6]])},
        ],
        options={"maxiter": 200, "ftol": 1e-10},
    )
    x = res.x[:6] if res.success and np.linalg.norm(residual(res.x[:6])) < 1e-4 else x0
    # The margin is often set by one or two joints along a stretch of the family: keep it (to
    # 1e-4 rad) and move to the point of that stretch nearest the middle of the ranges.
    t = _margin(x, lo, hi) - 1e-4
    res = minimize(
        lambda z: float(np.sum(((z - mid) / (hi - lo)) ** 2)),
        x,
        method="SLSQP",
        constraints=[on_family, {"type": "ineq", "fun": lambda z: np.concatenate([z - lo - t, hi - z - t])}],
        options={"maxiter": 200, "ftol": 1e-12},
    )
    if res.success and np.linalg.norm(residual(res.x)) < 1e-4:
        x = res.x
    return np.clip(np.round(x, 4), lo, hi)


def derive_seed_configurations(scene, seed: int = 0, n_starts: int = 400, names=None) -> dict:
    """``{name: (holder axis, q tuple)}`` for the families ``names`` (default all of :data:`SEED_AXES`).

    Family ``i`` of :data:`SEED_AXES` draws its starts from ``numpy.random.default_rng([seed, i])``,
    so each can be re-derived alone.
    """
    out = {}
    for i, (name, axis) in enumerate(SEED_AXES.items()):
        if names is None or name in names:
            q = derive_seed_configuration(scene, axis, np.random.default_rng([seed, i]), n_starts)
            out[name] = (axis, tuple(float(v) for v in q))
    return out


def seed_table(configs: dict) -> str:
    """``configs`` (from :func:`derive_seed_configurations`) as the source lines of the table above."""
    return "\n".join(f'    "{name}": (SEED_AXES["{name}"], {q}),' for name, (_, q) in configs.items())
