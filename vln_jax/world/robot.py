"""The Unitree Go2: its MJCF asset, names, home pose, and the MJCF of a Go2 world.

The asset ``vln_jax/assets/go2.xml`` (primitive collision geoms, MJX-friendly options) is
written from Unitree's public go2_description numbers; see the header of that file for sources.

Conventions (all from the asset):
- qpos [19] = trunk position (3, metres, world) + trunk quaternion (4, w x y z) + 12 joint angles
  (radians) in ``JOINT_NAMES`` order (legs FL, FR, RL, RR; per leg hip, thigh, calf).
- ctrl [12] = position targets (radians) of the ``ACTUATOR_NAMES`` position actuators, same
  order; kp = ``KP`` Nm/rad, kd = ``KD`` Nm s/rad, torques clipped to ``TORQUE_LIMITS``.
- Robot collision geoms are spheres in geom group 3 (feet contype 3, body contype 2, all with
  conaffinity 0: no self-collision); visual geoms are group 2 and never collide. The floor has
  conaffinity 3 (touches feet and body), house proxy geoms use conaffinity 2 (feet and body)
  and group 0, so a ray cast restricted to group 0 sees the house and never the robot.
- Sites ``head_camera`` and ``mast_camera`` have the trunk's orientation: +x is the optical axis,
  +z is up. (The MJCF ``<camera>`` elements of the same names use MuJoCo's convention.)

Home pose: joints (0, 0.9, -1.8) per leg, trunk level at ``STANDING_HEIGHT``, where the foot
spheres just touch the floor z = 0. With kp = 35 a target equal to the pose would sag under the
robot's weight (knees ~0.15-0.25 rad, trunk ~4 cm), so ``HOME_CTRL`` is the home pose plus the
gravity feed-forward ``tau / kp`` that holds it exactly (see ``standing_ctrl``).
"""

from __future__ import annotations

import pathlib
import xml.etree.ElementTree as ET
from collections.abc import Sequence

import mujoco
import numpy as np

GO2_XML: pathlib.Path = pathlib.Path(__file__).resolve().parents[1] / "assets" / "go2.xml"

LEGS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
_PARTS = ("hip", "thigh", "calf")
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{p}_joint" for leg in LEGS for p in _PARTS)
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{leg}_{p}" for leg in LEGS for p in _PARTS)
FOOT_GEOMS: tuple[str, ...] = tuple(
    f"{leg}_foot" for leg in LEGS
)  # spheres, contype 3 (floor and house)
FOOT_SITES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)  # foot sphere centres
BODY_GEOMS: tuple[str, ...] = (  # spheres, contype 2: a touch means a bump or a fall
    ("trunk_front", "trunk_rear", "head")
    + tuple(f"{leg}_hip_collision" for leg in LEGS)
    + tuple(f"{leg}_knee" for leg in LEGS)
)
TRUNK_BODY = "trunk"
ROOT_JOINT = "root"
IMU_SITE = "imu"
HEAD_CAMERA_SITE = "head_camera"
MAST_CAMERA_SITE = "mast_camera"

KP = 35.0  # Nm/rad, position actuator stiffness
KD = 0.5  # Nm s/rad, position actuator damping (kv)
TORQUE_LIMITS: np.ndarray = np.array([23.7, 23.7, 45.43] * 4)  # [12] Nm, hip, thigh, calf
FOOT_RADIUS = 0.022  # metres

# Trunk height (m) with the home joints and the foot spheres touching z = 0 (0.07 mm of
# penetration, so contacts are active from the first step; kinematic touch is at 0.28837).
STANDING_HEIGHT = 0.2883
HOME_JOINTS: np.ndarray = np.array([0.0, 0.9, -1.8] * 4)  # [12] rad
HOME_QPOS: np.ndarray = np.concatenate(
    [[0.0, 0.0, STANDING_HEIGHT, 1.0, 0.0, 0.0, 0.0], HOME_JOINTS]
)
# [12] rad: HOME_JOINTS + gravity feed-forward / KP, = standing_ctrl(load_model()) to 1e-4 rad.
# Hip +-0.071: each foot is 0.0955 m outboard of its abduction axis; knee +0.168: 36.8 N per
# foot, 0.166 m in front of the knee.
HOME_CTRL: np.ndarray = np.array(
    [
        -0.0710, 0.9109, -1.6322,
        0.0710, 0.9109, -1.6322,
        -0.0717, 0.9109, -1.6311,
        0.0717, 0.9109, -1.6311,
    ]
)  # fmt: skip

FLOOR_GEOM = (
    '<geom name="floor" type="plane" size="0 0 0.05" pos="0 0 0" contype="0" conaffinity="3" '
    'condim="3" group="0" friction="0.8 0.02 0.01" rgba="0.5 0.5 0.5 1"/>'
)


def _parse_go2() -> ET.Element:
    if not GO2_XML.is_file():
        raise FileNotFoundError(f"Go2 MJCF asset not found: {GO2_XML}")
    try:
        root = ET.parse(GO2_XML).getroot()
    except ET.ParseError as e:
        raise ValueError(f"Go2 MJCF asset {GO2_XML} is not well-formed XML: {e}") from e
    if root.tag != "mujoco" or root.find("worldbody") is None:
        raise ValueError(f"Go2 MJCF asset {GO2_XML} has no <mujoco><worldbody>: malformed asset")
    return root


def _parse_snippet(snippet: str, what: str, index: int) -> ET.Element:
    try:
        return ET.fromstring(snippet)
    except ET.ParseError as e:
        raise ValueError(
            f"{what}[{index}] is not a well-formed XML element ({e}): {snippet[:200]!r}"
        ) from e


def go2_world_xml(
    extra_worldbody: Sequence[str] = (),
    floor: bool = True,
    extra_sections: Sequence[str] = (),
) -> str:
    """MJCF string of the Go2 plus a floor plane and the given extras.

    Args:
      extra_worldbody: XML elements (``<geom .../>``, ``<body>...</body>``, ``<light/>``) appended
        to ``<worldbody>``; static house geoms should be group 0 with conaffinity 2.
      floor: add the infinite floor plane z = 0 (named ``floor``, conaffinity 3, group 0).
      extra_sections: top-level MJCF sections (``<custom>...</custom>``, ``<asset>...``) appended
        to ``<mujoco>``.
    Returns:
      An MJCF string loadable with ``mujoco.MjModel.from_xml_string``.
    """
    if isinstance(extra_worldbody, str) or isinstance(extra_sections, str):
        raise TypeError(
            "extra_worldbody and extra_sections are sequences of XML strings, not one string"
        )
    root = _parse_go2()
    worldbody = root.find("worldbody")
    assert worldbody is not None
    if floor:
        worldbody.insert(0, ET.fromstring(FLOOR_GEOM))
    for i, s in enumerate(extra_worldbody):
        worldbody.append(_parse_snippet(s, "extra_worldbody", i))
    for i, s in enumerate(extra_sections):
        root.append(_parse_snippet(s, "extra_sections", i))
    return ET.tostring(root, encoding="unicode")


def load_model(xml: str | None = None) -> mujoco.MjModel:
    """Compiled MuJoCo model of ``xml`` (default: ``go2_world_xml()``, the Go2 on a floor)."""
    if xml is None:
        xml = go2_world_xml()
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"MJCF of the Go2 world does not compile (asset {GO2_XML}): {e}") from e


def standing_ctrl(model: mujoco.MjModel, joints: np.ndarray = HOME_JOINTS) -> np.ndarray:
    """[12] position targets that hold the trunk level with ``joints`` [12] and feet on z = 0.

    Static equilibrium: gravity is carried by the minimum-norm set of foot forces (no internal
    horizontal forces), and each joint needs ``tau = g(q) - J^T f``; a position actuator gives
    ``kp * (ctrl - q)`` at rest, so ``ctrl = joints + tau / kp``.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.shape != (12,):
        raise ValueError(f"joints must have shape (12,), got {joints.shape}")
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    data.qpos[3] = 1.0
    data.qpos[7:19] = joints
    mujoco.mj_kinematics(model, data)
    foot_ids = [model.geom(g).id for g in FOOT_GEOMS]
    bottom = min(data.geom_xpos[g][2] - model.geom_size[g][0] for g in foot_ids)
    data.qpos[2] = -bottom
    mujoco.mj_forward(model, data)
    jac = []
    for g in foot_ids:
        point = data.geom_xpos[g] - np.array([0.0, 0.0, model.geom_size[g][0]])
        jp = np.zeros((3, model.nv))
        mujoco.mj_jac(model, data, jp, None, point, model.geom_bodyid[g])
        jac.append(jp)
    jac = np.concatenate(jac, axis=0)  # [12 foot force components, nv]
    bias = data.qfrc_bias.copy()  # gravity (qvel = 0)
    forces, *_ = np.linalg.lstsq(jac[:, :6].T, bias[:6], rcond=None)
    tau = bias[6:18] - jac[:, 6:18].T @ forces
    kp = model.actuator_gainprm[:12, 0]
    return joints + tau / kp
