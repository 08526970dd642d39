"""The holder: enough non-coplanar spheres, inside the field of view, clear of the samples."""

import itertools

import numpy as np
import pytest

from ctgym.config import load_config
from ctgym.geometry import VolumeGeometry
from ctgym.samples import MAX_RADIUS_MM, get_sample, standard_holder

SAMPLES = ["paper-1", "paper-2"]


def test_spheres_enough_and_not_coplanar():
    h = standard_holder()
    c = h.sphere_centres_mm
    assert c.shape[0] >= 6 and c.shape[1] == 3
    sv = np.linalg.svd(c - c.mean(axis=0), compute_uv=False)
    assert sv[-1] > 5.0  # spread out of the best-fit plane, mm (rms-weighted)
    # no four of them coplanar either: every 4-subset spans a volume
    vols = [abs(np.linalg.det(c[list(q[1:])] - c[q[0]])) / 6 for q in itertools.combinations(range(len(c)), 4)]
    assert min(vols) > 1.0
    # pairwise separation: shadows of neighbours are distinct
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)[np.triu_indices(len(c), 1)]
    assert d.min() > 4 * h.sphere_radius_mm


@pytest.mark.parametrize("config", ["fast", "paper"])
def test_spheres_inside_field_of_view_and_visible(config):
    cfg = load_config(config)
    scanner = cfg.scanner.setup()
    h = standard_holder()
    reach = np.linalg.norm(h.sphere_centres_mm, axis=1) + h.sphere_radius_mm
    assert reach.max() < scanner.fov_radius_mm
    assert reach.max() <= MAX_RADIUS_MM
    # the shadow of a sphere covers several binned pixels after magnification
    shadow_px = 2 * h.sphere_radius_mm * scanner.magnification / scanner.binned_pixel_mm
    assert shadow_px >= 2.5


def test_grip_and_stem():
    h = standard_holder()
    assert h.grip_z_mm == -150.0
    stem = [p for p in h.parts if not p.bounded]
    assert len(stem) == 1
    lo, _hi = stem[0].shape.bounds()
    assert lo[2] == pytest.approx(-95.0) and stem[0].material == "pom"
    assert all(p.material == "pom" for p in h.parts[:2])
    assert all(p.material == "aluminium" for p in h.parts[2:])


@pytest.mark.parametrize("name", SAMPLES)
def test_spheres_do_not_touch_the_sample(name):
    s = get_sample(name)
    rng = np.random.default_rng(0)
    # points filling every sphere, plus a 0.5 mm margin
    dirs = rng.standard_normal((4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = (s.sphere_radius_mm + 0.5) * rng.uniform(0, 1, 4000) ** (1 / 3)
    for c in s.sphere_centres_mm:
        pts = c + dirs * radii[:, None]
        for p in s.parts:
            if p.material != "air":
                assert not p.shape.contains(pts).any(), (name, c, p)


@pytest.mark.parametrize("name", SAMPLES)
def test_spheres_voxelise_as_holder_aluminium(name):
    s = get_sample(name)
    vg = VolumeGeometry.cube(200, 100.0)
    lab = s.labels(vg)
    hm = s.holder_mask(vg)
    for c in s.sphere_centres_mm:
        idx = tuple(np.argmin(np.abs(vg.axis_mm(a) - v)) for a, v in zip("zyx", c[::-1], strict=True))
        assert s.materials[lab[idx]] == "aluminium" and hm[idx]
    # the whole holder is within the bounding radius, except the stem below the cube
    assert s.bounding_radius_mm <= MAX_RADIUS_MM
