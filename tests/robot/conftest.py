"""Shared fixtures: one cell per test session (the model compiles in about 0.3 s)."""

from __future__ import annotations

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.robot import RobotCell


def dh_flange(q) -> np.ndarray:
    """Franka's published DH table (Craig convention): the flange pose ``(4, 4)`` in the base frame, m.

    An oracle independent of the MuJoCo model: a, d, alpha from Franka's "Robot and interface
    specifications" (the same numbers as franka_description).
    """
    a = [0, 0, 0, 0.0825, -0.0825, 0, 0.088, 0]
    d = [0.333, 0, 0.316, 0, 0.384, 0, 0, 0.107]
    alpha = [0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, 0]
    t = np.eye(4)
    for i in range(8):
        th = q[i] if i < 7 else 0.0
        ca, sa, ct, st = np.cos(alpha[i]), np.sin(alpha[i]), np.cos(th), np.sin(th)
        t = t @ np.array(
            [
                [ct, -st, 0, a[i]],
                [st * ca, ct * ca, -sa, -sa * d[i]],
                [st * sa, ct * sa, ca, ca * d[i]],
                [0, 0, 0, 1],
            ]
        )
    return t


def dh_sample_pose_lab(q, config) -> tuple[np.ndarray, np.ndarray]:
    """Sample pose in the lab frame ``(R, t mm)`` from the DH flange and the team's frame rules."""
    t = dh_flange(q)
    lab_to_world = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pos_world = t[:3, 3] + t[:3, 2] * config.robot.flange_to_sample_mm / 1000.0
    r_lab = lab_to_world.T @ t[:3, :3]
    t_lab = lab_to_world.T @ (pos_world - np.asarray(config.robot.isocentre_m)) * 1000.0
    return r_lab, t_lab


@pytest.fixture(scope="session")
def fast_config():
    return load_config("fast")


@pytest.fixture(scope="session")
def cell(fast_config):
    return RobotCell(fast_config)


# Configurations planted in the default cell (found once by a seeded random search).
PLANTED = {
    "table": [0.39, 1.74, 0.53, -1.81, -1.18, 2.37, 1.28],  # link 5 into the table top
    "detector": [1.33, 1.33, -0.12, -0.4, 0.02, 2.49, -0.67],  # hand into the detector housing
    "source": [0.43, 1.33, -1.53, -1.76, 0.15, 0.41, 1.15],  # link 6 into the tube head
    "self": [-2.78, -0.74, 1.63, -3.01, -1.94, 1.15, 0.19],  # link 2 against link 5
    "beam": [1.62, 1.3, -1.07, -1.55, 0.55, 2.71, -2.04],  # link 6 in the beam, touching nothing
}


@pytest.fixture(scope="session")
def planted():
    return {k: np.array(v) for k, v in PLANTED.items()}


@pytest.fixture(scope="session")
def dh():
    """The DH oracles: ``dh.flange(q)`` and ``dh.sample_pose_lab(q, config)``."""

    class _DH:
        flange = staticmethod(dh_flange)
        sample_pose_lab = staticmethod(dh_sample_pose_lab)

    return _DH
