"""The cell model: Franka's kinematics and limits, scanner placement, collision and beam checks."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from ctgym.errors import RobotError
from ctgym.robot.scene import HOME_Q, JOINT_LIMITS, LAB_TO_WORLD, build_scene


def test_flange_matches_franka_dh_table(cell, dh):
    rng = np.random.default_rng(0)
    scene = cell.scene
    data = mujoco.MjData(scene.model)
    for _ in range(50):
        q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        scene.kinematics(data, q)
        t = dh.flange(q)
        np.testing.assert_allclose(data.site_xpos[scene.flange_site], t[:3, 3], atol=1e-12)
        np.testing.assert_allclose(data.site_xmat[scene.flange_site].reshape(3, 3), t[:3, :3], atol=1e-12)


def test_sample_site_follows_the_team_frame_rules(cell, dh, fast_config):
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        r_lab, t_mm = cell.sample_pose(q)
        r_ref, t_ref = dh.sample_pose_lab(q, fast_config)
        np.testing.assert_allclose(r_lab, r_ref, atol=1e-12)
        np.testing.assert_allclose(t_mm, t_ref, atol=1e-9)


def test_joint_limits_are_frankas_published_ones(cell):
    published = np.array(
        [
            [-2.8973, 2.8973],
            [-1.7628, 1.7628],
            [-2.8973, 2.8973],
            [-3.0718, -0.0698],
            [-2.8973, 2.8973],
            [-0.0175, 3.7525],
            [-2.8973, 2.8973],
        ]
    )
    np.testing.assert_array_equal(cell.scene.model.jnt_range, published)
    assert cell.scene.model.nq == 7


def test_lab_frame_placement_puts_source_and_detector_on_the_beam(cell, fast_config):
    p = cell.scene.params
    setup = fast_config.scanner.setup()
    spot = p.lab_to_world([-setup.sod_mm, 0, 0])
    det = p.lab_to_world([setup.sdd_mm - setup.sod_mm, 0, 0])
    iso = np.asarray(fast_config.robot.isocentre_m)
    # lab x (beam) -> world +y, lab y -> world -x, lab z -> world +z
    np.testing.assert_allclose(spot, iso + np.array([0, -setup.sod_mm / 1000, 0]))
    np.testing.assert_allclose(det, iso + np.array([0, (setup.sdd_mm - setup.sod_mm) / 1000, 0]))
    np.testing.assert_allclose(LAB_TO_WORLD @ [0, 1, 0], [-1, 0, 0])
    # The beam cone's vertices are the spot and the four sensitive corners.
    m = cell.scene.model
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    g = cell.scene.beam_geom
    mesh = m.geom_dataid[g]
    verts = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    world = data.geom_xpos[g] + verts @ data.geom_xmat[g].reshape(3, 3).T
    expected = p.lab_to_world(p.beam_corners_lab_mm())
    for v in expected:
        assert np.min(np.linalg.norm(world - v, axis=1)) < 1e-6  # mesh vertices are float32
    half = setup.det_cols * setup.pixel_mm / 2
    assert np.isclose(np.abs(p.beam_corners_lab_mm()[1:, 1]).max(), half)
    # The detector housing is behind the sensitive plane and larger than it.
    det_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "detector_housing")
    lo = data.geom_xpos[det_geom] - m.geom_size[det_geom][[1, 0, 2]]
    assert lo[1] >= det[1] - 1e-9 and m.geom_size[det_geom][1] > half / 1000


def test_home_is_free_of_contacts_and_beam(cell):
    data = mujoco.MjData(cell.scene.model)
    cell.scene.kinematics(data, HOME_Q)
    assert cell.scene.contacts(data) == []
    assert cell.scene.beam_intruders(data) == []


@pytest.mark.parametrize(
    "name, part, other",
    [
        ("table", "link5_col", "table"),
        ("detector", "hand_col", "detector_housing"),
        ("source", "link6_col", "source_housing"),
        ("self", "link2_col", "link5_col"),
    ],
)
def test_planted_collisions_are_caught(cell, planted, name, part, other):
    data = mujoco.MjData(cell.scene.model)
    cell.scene.kinematics(data, planted[name])
    pairs = {frozenset((a, b)) for a, b, _ in cell.scene.contacts(data)}
    assert frozenset((part, other)) in pairs
    assert cell.scene.in_collision(data)


def test_planted_link_in_beam_is_caught(cell, planted):
    data = mujoco.MjData(cell.scene.model)
    cell.scene.kinematics(data, planted["beam"])
    assert cell.scene.contacts(data) == []
    assert "link6_col" in cell.scene.beam_intruders(data)


def _inside_pyramid(points, apex, corners) -> np.ndarray:
    """Points strictly inside the convex pyramid (apex + 4 base corners in order)."""
    centroid = (apex + corners.sum(axis=0)) / 5
    inside = np.ones(len(points), bool)
    faces = [(apex, corners[i], corners[(i + 1) % 4]) for i in range(4)] + [tuple(corners[:3])]
    for a, b, c in faces:
        n = np.cross(b - a, c - a)
        if n @ (centroid - a) < 0:
            n = -n
        inside &= (points - a) @ n > 0
    return inside


def test_beam_test_never_misses_a_hull_vertex_inside_the_cone(cell):
    """Oracle: any arm hull vertex strictly inside the pyramid means that geom is in the beam."""
    scene = cell.scene
    m = scene.model
    data = mujoco.MjData(m)
    p = scene.params
    pts = p.lab_to_world(p.beam_corners_lab_mm())
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(300):
        q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        scene.kinematics(data, q)
        flagged = set(scene.beam_intruders(data))
        for g in scene.arm_geoms:
            mesh = m.geom_dataid[g]
            if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            verts = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
            world = data.geom_xpos[g] + verts @ data.geom_xmat[g].reshape(3, 3).T
            if _inside_pyramid(world, pts[0], pts[1:]).any():
                hits += 1
                assert scene._geom_label(int(g)) in flagged
    assert hits > 20  # the oracle was exercised


def test_sample_radius_is_a_parameter(fast_config):
    small = build_scene(fast_config, sample_radius_mm=20.0)
    m = small.model
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "sample_sphere")
    assert np.isclose(m.geom_size[g][0], 0.020)
    with pytest.raises(RobotError, match="sample_radius_mm"):
        build_scene(fast_config, sample_radius_mm=0.0)


def test_render_returns_an_image_or_a_clear_error(cell):
    try:
        img = cell.render(width=64, height=48)
    except RobotError as exc:
        assert "MUJOCO_GL=egl or osmesa" in str(exc)
    else:
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert img.std() > 0  # not a blank frame
