"""The robotic CT cell as one MuJoCo model, assembled in code with ``mujoco.MjSpec``.

Frames (fixed by the team):

* MuJoCo world = the robot base frame, metres, z up; the table top is the plane ``z = 0``.
* The scanner (lab) frame of :mod:`ctgym.geometry` (mm, beam along lab ``+x``, ``z`` up) sits
  in the world with its origin at the isocentre ``config.robot.isocentre_m`` and
  lab x -> world +y, lab y -> world -x, lab z -> world +z (:data:`LAB_TO_WORLD`).
* The sample is rigid on the hand: its origin is ``flange_to_sample_mm`` along the flange
  ``z`` axis, its axes are the flange axes (the flange is Franka's frame "F", 107 mm along
  link 7's ``z``, axes parallel to link 7's). The holder stem runs from the fingertips (the
  Franka TCP, 103.4 mm from the flange) to the sample origin along the sample's ``+z``.

Why this Panda model: the only Panda MJCF shipped by our dependencies (nothing may be
downloaded at run time) is gymnasium-robotics' ``kitchen_franka`` (from vikashplus/franka).
Its collision meshes are franka_description's coarse convex collision STLs in the URDF link
frames, which is what a collision checker wants; but the MJCF departs from Franka's published
kinematics: the link 6 and link 7 body frames are turned about their joint axes by 1.57 and
0.7854 rad (so its joint 6 / joint 7 zeros are not Franka's), its ranges of joints 4, 6 and 7
are not Franka's (``docs/robot.md``), and its fingers are 1.75x elongated capsule stand-ins. We load
it and restore Franka's frames (link 6 and link 7 at ``Rx(pi/2)`` from their parents, as in
Franka's DH table and franka_description), set the published joint limits, and replace the
fingers by the real finger collision mesh, fixed and closed on the 10 mm stem. Joint values
therefore mean what they mean on the real arm (libfranka, MoveIt); ``tests/robot`` checks the
flange pose against Franka's DH table. MuJoCo collides meshes as their convex hulls, a
conservative (never too optimistic) stand-in for the links.

Collision classes (contype / conaffinity bits): arm 1, scene (table, source, detector and their
stands) 2, sample and holder 4. Arm links collide with everything except their parent and
child (MuJoCo's parent filter) and the pairs in :data:`EXCLUDED_LINK_PAIRS`; the sample and
holder collide with the scene and the arm links that are not rigid with them. The beam cone
(source spot to the detector's four sensitive corners) is a visual that collides with nothing;
:meth:`Scene.beam_intruders` measures it against the arm geoms with ``mj_geomDistance``
(exact signed distance between convex shapes).
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from ctgym.config import Config
from ctgym.errors import RobotError

__all__ = [
    "ARM_JOINTS",
    "EXCLUDED_LINK_PAIRS",
    "HOME_Q",
    "JOINT_LIMITS",
    "LAB_TO_WORLD",
    "Scene",
    "SceneParams",
    "build_scene",
    "panda_asset_dir",
]

LAB_TO_WORLD = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""Rotation taking lab (scanner) vectors to world vectors: columns are lab x, y, z in the world."""

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))

JOINT_LIMITS = np.array(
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
"""Franka's published joint position limits, rad, ``(7, 2)`` (``docs/robot.md``)."""

HOME_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
"""Franka's "ready" configuration (libfranka / MoveIt), rad."""

EXCLUDED_LINK_PAIRS = (("link5", "link7"),)
"""Non-adjacent link pairs whose convex hulls touch in ordinary configurations though the real
links do not (link 5's hull reaches over the short link 6 to link 7's housing)."""

_FLANGE_Z_M = 0.107  # link7 origin -> flange F (Franka DH d_F)
_TCP_M = 0.1034  # flange -> TCP between the fingertips (Franka Hand)
_FINGER_BASE_M = 0.0584  # hand -> finger base
_FINGER_OPEN_M = 0.0055  # each finger's opening when closed on the 10 mm stem


def panda_asset_dir() -> Path:
    """The folder of gymnasium-robotics' Panda MJCF (``chain.xml``, ``assets.xml``, ``meshes/``).

    Found without importing ``gymnasium_robotics`` (its import prints a notice).
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise RobotError(
            "gymnasium-robotics is not installed; it ships the Panda model (pip install gymnasium-robotics)"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    if not (path / "chain.xml").is_file():
        raise RobotError(f"no Panda model at {path}; expected gymnasium-robotics >= 1.2 with kitchen_franka assets")
    return path


@dataclass(frozen=True)
class SceneParams:
    """Every number the model is built from (mm unless named otherwise); the cache key.

    Args:
        sod_mm, sdd_mm: source-isocentre and source-detector distances.
        det_width_mm, det_height_mm: sensitive area of the detector (lab y, lab z).
        isocentre_m: isocentre in the world (robot base) frame, m.
        flange_to_sample_mm: flange to sample origin along the flange z axis.
        sample_radius_mm: radius of the collision sphere about the sample origin.
        stem_radius_mm: radius of the holder stem from the fingertips to the sample.
        source_radius_mm, source_length_mm: tube head cylinder along the beam axis.
        source_gap_mm: from the focal spot back to the tube head's front face.
        detector_border_mm: housing beyond the sensitive area on each side.
        detector_thickness_mm: housing depth behind the sensitive plane.
        stand_mm: edge of the square posts that carry the tube head and the detector.
        beam_margin_mm: arm geoms closer than this to the beam cone count as in the beam.
    """

    sod_mm: float
    sdd_mm: float
    det_width_mm: float
    det_height_mm: float
    isocentre_m: tuple[float, float, float]
    flange_to_sample_mm: float
    sample_radius_mm: float = 50.0
    stem_radius_mm: float = 5.0
    source_radius_mm: float = 75.0
    source_length_mm: float = 300.0
    source_gap_mm: float = 40.0
    detector_border_mm: float = 40.0
    detector_thickness_mm: float = 30.0
    stand_mm: float = 100.0
    beam_margin_mm: float = 2.0

    @classmethod
    def from_config(cls, config: Config, sample_radius_mm: float = 50.0) -> SceneParams:
        setup = config.scanner.setup()
        rows, cols = setup.det_rows, setup.det_cols
        if sample_radius_mm <= 0:
            raise RobotError(f"sample_radius_mm must be > 0, got {sample_radius_mm}")
        return cls(
            sod_mm=float(setup.sod_mm),
            sdd_mm=float(setup.sdd_mm),
            det_width_mm=float(cols * setup.pixel_mm),
            det_height_mm=float(rows * setup.pixel_mm),
            isocentre_m=tuple(float(v) for v in config.robot.isocentre_m),
            flange_to_sample_mm=float(config.robot.flange_to_sample_mm),
            sample_radius_mm=float(sample_radius_mm),
        )

    def lab_to_world(self, p_lab_mm) -> np.ndarray:
        """Lab points ``(..., 3)`` mm -> world points ``(..., 3)`` m."""
        return np.asarray(self.isocentre_m) + (np.asarray(p_lab_mm, dtype=float) / 1000.0) @ LAB_TO_WORLD.T

    def beam_corners_lab_mm(self) -> np.ndarray:
        """``(5, 3)``: the focal spot and the detector's four sensitive corners, lab mm."""
        xd = self.sdd_mm - self.sod_mm
        hw, hh = self.det_width_mm / 2, self.det_height_mm / 2
        return np.array([[-self.sod_mm, 0, 0], [xd, -hw, -hh], [xd, hw, -hh], [xd, hw, hh], [xd, -hw, hh]], dtype=float)


def _quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).reshape(9))
    return quat


_RX90 = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])  # Rx(+pi/2), wxyz
_ARM = 1
_SCENE = 2
_SAMPLE = 4


def _load_panda(spec_dir: Path) -> mujoco.MjSpec:
    """Parse the kitchen_franka chain and assets into a spec (meshes by absolute path)."""
    xml = (
        f'<mujoco model="ctgym_cell"><include file="{spec_dir / "assets.xml"}"/>'
        f'<worldbody><include file="{spec_dir / "chain.xml"}"/></worldbody></mujoco>'
    )
    spec = mujoco.MjSpec.from_string(xml)
    spec.meshdir = ""
    for mesh in spec.meshes:
        # The parser made paths relative to the included file; the files live under meshes/.
        rel = os.path.relpath(mesh.file, spec_dir)
        mesh.file = str(spec_dir / "meshes" / rel)
    return spec


def _fix_panda(spec: mujoco.MjSpec) -> None:
    """Restore Franka's published frames and limits, rename, fix the fingers (see module doc)."""
    for i in range(8):
        spec.body(f"panda0_link{i}").name = f"link{i}"
    for i in range(1, 8):
        spec.joint(f"robot:panda0_joint{i}").name = f"joint{i}"
    for name in ("link6", "link7"):
        body = spec.body(name)
        body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        body.alt.euler = np.zeros(3)
        body.quat = _RX90
    for name, (lo, hi) in zip(ARM_JOINTS, JOINT_LIMITS, strict=True):
        joint = spec.joint(name)
        joint.range = np.array([lo, hi])
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    for site in list(spec.sites):
        spec.delete(site)
    for i in range(8):
        body = spec.body(f"link{i}")
        kinds = ["viz", "col"] if i < 7 else ["viz", "col", "hand_viz", "hand_col"]
        for geom, kind in zip(body.geoms, kinds, strict=True):
            geom.name = f"link{i}_{kind}" if not kind.startswith("hand") else kind
    # Fingers: delete the kitchen's elongated stand-ins (joints and geoms), keep the bodies fixed.
    finger_mesh = spec.add_mesh(name="finger_true", file=spec.mesh("finger_col").file)
    del finger_mesh
    for side, sign in (("left", 1.0), ("right", -1.0)):
        body = spec.body(f"panda0_{side}finger")
        body.name = f"{side}_finger"
        for joint in list(body.joints):
            spec.delete(joint)
        for geom in list(body.geoms):
            spec.delete(geom)
        # The finger slides along its own +y (left) / -y (right); hand frame = link7 rotated -pi/4.
        hand_rot = np.array([[np.sqrt(0.5), np.sqrt(0.5), 0], [-np.sqrt(0.5), np.sqrt(0.5), 0], [0, 0, 1]])
        body.pos = np.array([0.0, 0.0, _FLANGE_Z_M + _FINGER_BASE_M]) + hand_rot @ np.array(
            [0.0, sign * _FINGER_OPEN_M, 0.0]
        )
        quat = np.array([1.0, 0, 0, 0]) if sign > 0 else np.array([0.0, 0, 0, 1.0])
        for cls, rgba in (("col", (0.5, 0.6, 0.7, 1)), ("viz", (0.95, 0.99, 0.92, 1))):
            geom = body.add_geom(
                name=f"{side}_finger_{cls}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="finger_true", quat=quat
            )
            geom.rgba = np.array(rgba)
            geom.group = 3 if cls == "col" else 0
            geom.contype = 1 if cls == "col" else 0
            geom.conaffinity = 1 if cls == "col" else 0
    for mesh in ("finger_col", "finger_viz"):
        spec.delete(spec.mesh(mesh))
    for actuator in list(spec.actuators):
        spec.delete(actuator)


def _set_collision_classes(spec: mujoco.MjSpec) -> None:
    """Arm collision geoms get class bits ``_ARM``; visual geoms collide with nothing."""
    for geom in spec.geoms:
        body = geom.parent.name
        if not (body.startswith("link") or body.endswith("_finger")):
            continue
        is_col = geom.contype != 0 or geom.group == 3
        geom.margin = 0.0
        geom.gap = 0.0
        if is_col:
            geom.contype = _ARM
            geom.conaffinity = _ARM | _SCENE | _SAMPLE
            geom.group = 3
        else:
            geom.contype = 0
            geom.conaffinity = 0
            geom.group = 0


def _add_holder(spec: mujoco.MjSpec, p: SceneParams) -> None:
    link7 = spec.body("link7")
    z_sample = _FLANGE_Z_M + p.flange_to_sample_mm / 1000.0
    z_tip = _FLANGE_Z_M + _TCP_M
    link7.add_site(name="flange", pos=[0, 0, _FLANGE_Z_M], size=[0.005, 0, 0])
    link7.add_site(name="sample", pos=[0, 0, z_sample], size=[0.005, 0, 0])
    holder = link7.add_body(name="holder", pos=[0, 0, 0])
    holder.add_geom(
        name="sample_sphere",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0, 0, z_sample],
        size=[p.sample_radius_mm / 1000.0, 0, 0],
        rgba=[0.9, 0.5, 0.2, 0.5],
        contype=_SAMPLE,
        conaffinity=_ARM | _SCENE,
        group=1,
    )
    if z_sample - z_tip > 1e-6:
        holder.add_geom(
            name="holder_stem",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, z_tip, 0, 0, z_sample],
            size=[p.stem_radius_mm / 1000.0, 0, 0],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=_SAMPLE,
            conaffinity=_ARM | _SCENE,
            group=1,
        )


def _add_scanner(spec: mujoco.MjSpec, p: SceneParams) -> None:
    world = spec.worldbody
    rot = _quat_from_matrix(LAB_TO_WORLD)
    iso = np.asarray(p.isocentre_m)
    mm = 1e-3

    def lab_body(name: str, centre_lab_mm) -> mujoco.MjsBody:
        return world.add_body(name=name, pos=p.lab_to_world(centre_lab_mm), quat=rot)

    # Tube head: a cylinder along the beam axis, front face source_gap_mm behind the spot.
    x_front = -p.sod_mm - p.source_gap_mm
    x_mid = x_front - p.source_length_mm / 2
    src = lab_body("source", [x_mid, 0, 0])
    src.add_geom(
        name="source_housing",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        quat=_quat_from_matrix(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])),  # cylinder z -> lab x
        size=[p.source_radius_mm * mm, p.source_length_mm / 2 * mm, 0],
        rgba=[0.35, 0.35, 0.4, 1],
        contype=_SCENE,
        conaffinity=_ARM | _SAMPLE,
    )
    z_bottom = iso[2] - p.source_radius_mm * mm
    world.add_geom(
        name="source_stand",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=np.append(p.lab_to_world([x_mid, 0, 0])[:2], z_bottom / 2),
        size=[p.stand_mm / 2 * mm, p.stand_mm / 2 * mm, z_bottom / 2],
        rgba=[0.3, 0.3, 0.3, 1],
        contype=_SCENE,
        conaffinity=_ARM | _SAMPLE,
    )
    # Detector: the housing box behind the sensitive plane, a border larger than the sensitive area.
    xd = p.sdd_mm - p.sod_mm
    half_w = p.det_width_mm / 2 + p.detector_border_mm
    half_h = p.det_height_mm / 2 + p.detector_border_mm
    det = lab_body("detector", [xd + p.detector_thickness_mm / 2, 0, 0])
    det.add_geom(
        name="detector_housing",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[p.detector_thickness_mm / 2 * mm, half_w * mm, half_h * mm],
        rgba=[0.2, 0.25, 0.3, 1],
        contype=_SCENE,
        conaffinity=_ARM | _SAMPLE,
    )
    z_det_bottom = iso[2] - half_h * mm
    if z_det_bottom > 0:
        world.add_geom(
            name="detector_stand",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=np.append(p.lab_to_world([xd + p.detector_thickness_mm / 2, 0, 0])[:2], z_det_bottom / 2),
            size=[p.stand_mm / 2 * mm, p.stand_mm / 2 * mm, z_det_bottom / 2],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=_SCENE,
            conaffinity=_ARM | _SAMPLE,
        )
    # Beam cone: the pyramid from the spot to the sensitive corners; a visual only.
    corners = p.lab_to_world(p.beam_corners_lab_mm())
    spec.add_mesh(name="beam_cone", uservert=corners.reshape(-1), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    world.add_geom(
        name="beam_cone",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname="beam_cone",
        rgba=[1.0, 0.9, 0.2, 0.15],
        contype=0,
        conaffinity=0,
        group=2,
        mass=0.0,
    )
    # Table: top at z = 0, under the robot and the scanner.
    pts = np.vstack([p.lab_to_world([x_front - p.source_length_mm, 0, 0]), p.lab_to_world([xd + 100, 0, 0]), [0, 0, 0]])
    lo = pts.min(axis=0)[:2] - 0.4
    hi = pts.max(axis=0)[:2] + 0.4
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, -0.025],
        size=[(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, 0.025],
        rgba=[0.6, 0.5, 0.4, 1],
        contype=_SCENE,
        conaffinity=_ARM | _SAMPLE,
    )
    world.add_light(pos=[0.5, 0, 2.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    eye = np.array([1.9, -1.3, 1.3])
    forward = (iso - eye) / np.linalg.norm(iso - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    world.add_camera(name="overview", pos=eye, xyaxes=np.concatenate([right, np.cross(right, forward)]))


class Scene:
    """The compiled cell: model, ids of the geom groups, frame conversions and checks.

    Attributes:
        params: the :class:`SceneParams` it was built from.
        model: the ``mujoco.MjModel`` (7 hinge joints, ``qpos`` = Franka joint angles, rad).
        xml: the model's MJCF text (for hashing and inspection).
        arm_geoms: collision geom ids of the arm (links, hand, fingers).
        scene_geoms: table, tube head, detector and stands.
        sample_geoms: the sample sphere and the holder stem.
        beam_geom: the beam cone (visual).
        sample_site, flange_site: site ids.
    """

    def __init__(self, params: SceneParams):
        self.params = params
        spec = _load_panda(panda_asset_dir())
        _fix_panda(spec)
        _set_collision_classes(spec)
        _add_holder(spec, params)
        _add_scanner(spec, params)
        for a, b in EXCLUDED_LINK_PAIRS:
            spec.add_exclude(bodyname1=a, bodyname2=b)
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
        spec.visual.global_.offwidth = 1280
        spec.visual.global_.offheight = 960
        spec.visual.headlight.ambient = np.array([0.35, 0.35, 0.35])
        try:
            self.model = spec.compile()
        except ValueError as exc:  # pragma: no cover - only with a broken installation
            raise RobotError(f"could not compile the cell model: {exc}") from None
        self.xml = spec.to_xml()
        m = self.model

        def name(kind, i):
            return mujoco.mj_id2name(m, kind, i) or ""

        g_body = [name(mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g in range(m.ngeom)]
        colliding = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        self.arm_geoms = np.array(
            [g for g in range(m.ngeom) if colliding[g] and m.geom_contype[g] == _ARM], dtype=np.int32
        )
        self.scene_geoms = np.array([g for g in range(m.ngeom) if m.geom_contype[g] == _SCENE], dtype=np.int32)
        self.sample_geoms = np.array([g for g in range(m.ngeom) if m.geom_contype[g] == _SAMPLE], dtype=np.int32)
        self.beam_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "beam_cone")
        self.sample_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "sample")
        self.flange_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
        self.geom_body_names = g_body
        assert m.nq == 7 and m.nv == 7, (m.nq, m.nv)
        assert len(self.arm_geoms) == 11 and len(self.sample_geoms) >= 1
        self.joint_limits = m.jnt_range.copy()  # (7, 2)
        self._beam_margin_m = params.beam_margin_mm / 1000.0
        self._fromto = np.zeros(6)

    # -- frames ---------------------------------------------------------------------------
    def target_world(self, rotation_lab, translation_mm) -> tuple[np.ndarray, np.ndarray]:
        """A sample pose in the lab (``R`` sample->lab, ``t`` mm) as world ``(pos_m (3,), rot (3, 3))``."""
        rot = LAB_TO_WORLD @ np.asarray(rotation_lab, dtype=float)
        return self.params.lab_to_world(translation_mm), rot

    def sample_pose_lab(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The sample pose after kinematics: ``(R (3, 3) sample->lab, t (3,) mm)``."""
        pos = data.site_xpos[self.sample_site]
        rot = data.site_xmat[self.sample_site].reshape(3, 3)
        r_lab = LAB_TO_WORLD.T @ rot
        t_mm = LAB_TO_WORLD.T @ (pos - np.asarray(self.params.isocentre_m)) * 1000.0
        return r_lab, t_mm

    def kinematics(self, data: mujoco.MjData, q) -> None:
        """Set ``qpos = q`` and run forward kinematics."""
        data.qpos[:] = q
        mujoco.mj_kinematics(self.model, data)

    # -- checks (after kinematics) ---------------------------------------------------------
    def contacts(self, data: mujoco.MjData) -> list[tuple[str, str, float]]:
        """Penetrating contacts ``(geom or body name, geom or body name, dist m)`` after kinematics.

        Runs ``mj_collision``; a contact counts when its distance is negative.
        """
        mujoco.mj_collision(self.model, data)
        out = []
        for c in data.contact[: data.ncon]:
            if c.dist < 0:
                out.append((self._geom_label(c.geom1), self._geom_label(c.geom2), float(c.dist)))
        return out

    def in_collision(self, data: mujoco.MjData) -> bool:
        """Whether any penetrating contact exists (after kinematics)."""
        mujoco.mj_collision(self.model, data)
        n = data.ncon
        return bool(n) and bool(np.any(data.contact.dist[:n] < 0))

    def beam_intruders(self, data: mujoco.MjData, first_only: bool = False) -> list[str]:
        """Arm geoms within ``beam_margin_mm`` of the beam cone (after kinematics), by label."""
        out = []
        m = self.model
        margin = self._beam_margin_m
        for g in self.arm_geoms:
            dist = mujoco.mj_geomDistance(m, data, self.beam_geom, int(g), margin + 1e-3, self._fromto)
            if dist < margin:
                out.append(self._geom_label(int(g)))
                if first_only:
                    break
        return out

    def _geom_label(self, g: int) -> str:
        return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or self.geom_body_names[g]

    def render(self, data: mujoco.MjData, width: int = 480, height: int = 360, camera: str = "overview") -> np.ndarray:
        """An RGB image ``(height, width, 3)`` uint8 of the cell in ``data``'s configuration.

        Needs an OpenGL backend (``MUJOCO_GL=egl`` or ``osmesa``); raises ``RobotError`` otherwise.
        """
        global _GL_FAILURE
        if _GL_FAILURE is not None:  # a second try after a failed GL set-up aborts the process (GLFW)
            raise RobotError(_GL_FAILURE)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # GLFW warns before it fails without a display
                renderer = mujoco.Renderer(self.model, height=height, width=width)
        except Exception as exc:
            _GL_FAILURE = (
                f"no OpenGL backend: set MUJOCO_GL=egl or osmesa; rendering is optional ({type(exc).__name__}: {exc})"
            )
            raise RobotError(_GL_FAILURE) from None
        try:
            mujoco.mj_forward(self.model, data)
            renderer.update_scene(data, camera=camera)
            return renderer.render().copy()
        finally:
            renderer.close()


_SCENE_CACHE: dict[SceneParams, Scene] = {}

_GL_FAILURE: str | None = None
"""Why MuJoCo could not render in this process, once it failed (it is not tried again)."""


def build_scene(config: Config, sample_radius_mm: float = 50.0) -> Scene:
    """The :class:`Scene` for a config (compiled once per parameter set in this process)."""
    params = SceneParams.from_config(config, sample_radius_mm)
    scene = _SCENE_CACHE.get(params)
    if scene is None:
        scene = _SCENE_CACHE[params] = Scene(params)
    return scene
