"""The point of calibrating: a reconstruction with the calibrated geometry beats the commanded one."""

import numpy as np
import pytest
import torch

from ctgym.calibration import calibrate
from ctgym.config import load_config
from ctgym.ct.physics import bin_measurement, ground_truth_volume, simulate
from ctgym.ct.reconstruct import reconstruct
from ctgym.errors import CalibrationError
from ctgym.geometry import ConeBeamGeometry, rotation_from_direction, rotation_matrix
from ctgym.samples import get_sample


@pytest.mark.slow  # 24 full-resolution views simulated and calibrated: minutes on 2 cores
def test_calibrated_reconstruction_beats_commanded():
    """Paper sample 1 from 24 well-spread views (Fibonacci directions), with an arm whose poses
    are off by 0.5 deg and 1 mm: simulated with the physics (noise, beam hardening, the finer
    96^3 grid), reconstructed on the fast config's 48^3 grid with the calibrated and with the
    commanded geometry. (With the default 0.1 deg and 0.2 mm the arm's error is a tenth of a
    2 mm voxel, too small for this grid to tell; see scripts/bench_calibration.py.)"""
    err_deg, err_mm = 0.5, 1.0
    cfg = load_config(
        "fast",
        {
            "calibration.prior_deg": err_deg,
            "calibration.prior_mm": err_mm,
            "calibration.gate_mm": 4.0,
        },
    )
    scanner = cfg.scanner.setup()
    sample = get_sample("paper-1")
    rng = np.random.default_rng(0)
    n = 24
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], axis=1)
    proj, cal, cmd = [], [], []
    for d in dirs:
        r_cmd = rotation_from_direction(d, rng.uniform(0, 2 * np.pi))
        t_cmd = np.zeros(3)
        r_real = rotation_matrix(rng.normal(size=3), np.radians(err_deg) * rng.normal()) @ r_cmd
        t_real = rng.normal(size=3) * err_mm
        meas = simulate(sample, scanner.geometry(r_real, t_real, binning=1), cfg, rng, device="cpu")
        try:
            res = calibrate(meas.projections[0], sample, scanner, r_cmd, t_cmd, cfg.calibration)
        except CalibrationError:
            continue  # the paper's third case: the view is left out of the pool
        proj.append(bin_measurement(meas, scanner.binning).projections)
        cal.append(res.geometry)
        cmd.append(scanner.geometry(r_cmd, t_cmd))
    assert len(proj) >= 14  # the rest refused (too few clear spheres), as the paper leaves them out
    vol = cfg.recon.final_geometry()
    truth = ground_truth_volume(sample, vol, cfg.physics)
    p = torch.cat(proj)

    def error(geoms):
        x = reconstruct(p, vol, ConeBeamGeometry.concatenate(geoms), iterations=15, tikhonov=cfg.recon.tikhonov)
        return float(torch.linalg.norm(x - truth) / torch.linalg.norm(truth))

    e_cal, e_cmd = error(cal), error(cmd)
    print(f"relative L2 error: calibrated {e_cal:.4f}, commanded {e_cmd:.4f}")
    assert e_cal < 0.95 * e_cmd
