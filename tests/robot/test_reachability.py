"""Reachability maps: contents, worker independence, the cache and the FITS / PNG output."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.errors import RobotError
from ctgym.robot import RobotCell
from ctgym.robot.reachability import ReachabilityMap, _ring_span, reachability_map, write_reachability


@pytest.fixture(scope="module")
def map2(cell, tmp_path_factory):
    return reachability_map(cell, 2, cache_dir=tmp_path_factory.mktemp("cache"), n_workers=1)


def test_map_shapes_and_valid_entries(cell, map2):
    assert map2.nside == 2 and map2.npix == 48
    assert map2.reachable.shape == (48,) and map2.q.shape == (48, 7)
    assert 0.3 < map2.reachable_fraction < 0.9
    dirs = np.array(hp.pix2vec(2, np.arange(48), nest=False)).T
    for pix in np.flatnonzero(map2.reachable):
        chk = cell.check(map2.q[pix], _rotation(dirs[pix], map2.roll_rad[pix]))
        assert chk.valid, pix
    assert np.all(np.isnan(map2.q[~map2.reachable])) and np.all(np.isnan(map2.roll_rad[~map2.reachable]))


def _rotation(direction, roll):
    from ctgym.geometry import rotation_from_direction

    return rotation_from_direction(direction, roll)


def test_map_unreachable_where_the_holder_runs_along_the_beam(cell, map2):
    # Beam within 10 deg of the stem axis (the sample's z), either way: the hand and fingers, rigid
    # on the axis 141 to 279 mm from the sample, are in the beam for every roll. (The hand first
    # clears it 16 deg off the axis with the holder toward the source, 37 deg toward the detector.)
    for sign in (1.0, -1.0):
        for tilt in np.radians([0.0, 5.0, 10.0]):
            for phi in np.arange(8) * np.pi / 4:
                d = np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), sign * np.cos(tilt)])
                assert cell.solve(d) is None, (sign, np.degrees(tilt), np.degrees(phi))
    z = hp.pix2vec(2, np.arange(48), nest=False)[2]
    assert not map2.reachable[z < -0.9].any()  # 23.6 deg off the axis, holder toward the detector
    assert map2.reachable[np.abs(z) < 0.1].all()  # the equator: beam across the stem


def test_map_does_not_depend_on_the_number_of_workers(cell, map2, tmp_path):
    two = reachability_map(cell, 2, cache_dir=tmp_path, n_workers=2)
    np.testing.assert_array_equal(two.reachable, map2.reachable)
    np.testing.assert_array_equal(two.q, map2.q)


def test_cache_hits_and_invalidates_when_the_scene_changes(cell, tmp_path):
    first = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 1
    again = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    np.testing.assert_array_equal(again.q, first.q)
    assert again.key == first.key
    # Settings that do not touch the scene or the solver share the cache entry ...
    same = RobotCell(load_config("fast", {"robot.pose_error_deg": 0.5, "robot.exposure_s": 3.0}))
    assert same.cache_key() == cell.cache_key()
    # ... a different source distance, sample radius or roll count does not.
    for other in (
        RobotCell(load_config("fast", {"scanner.sod_mm": 320.0})),
        RobotCell(load_config("fast"), sample_radius_mm=40.0),
        RobotCell(load_config("fast", {"robot.n_rolls": 12})),
    ):
        assert other.cache_key() != cell.cache_key()
    reachability_map(RobotCell(load_config("fast", {"scanner.sod_mm": 320.0})), 1, cache_dir=tmp_path, n_workers=1)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert not list(tmp_path.glob("*.tmp*"))


def test_cache_key_changes_with_the_fixed_ik_seeds(cell, monkeypatch):
    import ctgym.robot.cell as cell_module

    key = cell.cache_key()
    seeds = dict(cell_module.SEED_CONFIGURATIONS)
    axis, q = seeds["above"]
    seeds["above"] = (axis, (0.1, *q[1:]))
    monkeypatch.setattr(cell_module, "SEED_CONFIGURATIONS", seeds)
    assert cell.cache_key() != key


def test_corrupt_cache_file_is_recomputed(cell, tmp_path):
    first = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    path = next(tmp_path.glob("*.npz"))
    path.write_bytes(b"not an npz")
    again = reachability_map(cell, 1, cache_dir=tmp_path, n_workers=1)
    np.testing.assert_array_equal(again.reachable, first.reachable)
    assert ReachabilityMap.load(path).key == first.key


def test_ring_spans_partition_the_sphere_into_rings():
    for nside in (1, 2, 3, 19):
        z = hp.pix2vec(nside, np.arange(hp.nside2npix(nside)), nest=False)[2]
        covered = []
        for ring in range(4 * nside - 1):
            start, count = _ring_span(nside, ring)
            pix = np.arange(start, start + count)
            assert np.ptp(z[pix]) < 1e-12
            covered.extend(pix)
        assert covered == list(range(hp.nside2npix(nside)))


def test_write_reachability_writes_fits_and_png(tmp_path, monkeypatch):
    monkeypatch.setenv("CTGYM_CACHE", str(tmp_path / "cache"))
    summary = write_reachability("fast", 2, tmp_path / "out")
    assert summary["nside"] == 2 and summary["npix"] == 48
    reach, roll = hp.read_map(summary["fits"], field=(0, 1), nest=False)
    assert reach.shape == (48,)
    assert summary["reachable_fraction"] == pytest.approx(reach.mean())
    assert np.all(roll[reach == 0] == hp.UNSEEN) and np.all(np.abs(roll[reach == 1]) <= 2 * np.pi)
    png = (tmp_path / "out" / "reachability_nside2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((tmp_path / "cache" / "reachability").glob("*.npz"))
    assert not list((tmp_path / "out").glob("*.tmp*"))


def test_bad_nside_raises(cell, tmp_path):
    with pytest.raises(RobotError, match="nside"):
        reachability_map(cell, 0, cache_dir=tmp_path)
