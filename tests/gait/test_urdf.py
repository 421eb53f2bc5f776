"""The URDF (gait.urdf): well formed, loaded by MuJoCo, and its kinematics, limits and inertials
are those of the robot description, the gait FK and the MuJoCo world."""
import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from gait.kinematics import LegKinematics
from gait.link_frames import LINK_BASE, base_poses, link_names
from gait.robot import JOINT_NAMES, LEG_NAMES, N_JOINTS, Link, load_robot
from gait.urdf import AXES, LINK_RADIUS, robot_urdf

from conftest import quat_to_matrix

mujoco = pytest.importorskip("mujoco")

ROBOT = load_robot()
JOINTS = [f"{leg}_{joint}" for leg in LEG_NAMES for joint in JOINT_NAMES]
# MuJoCo fuses bodies without joints into their parents by default (the feet, and the root
# into the world); kept apart here so every link's frame can be checked.
MUJOCO_EXTENSION = '<mujoco><compiler fusestatic="false" discardvisual="false"/></mujoco>'


def load_urdf(robot=ROBOT):
    text = robot_urdf(robot)
    root = ET.fromstring(text)
    root.insert(0, ET.fromstring(MUJOCO_EXTENSION))
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def body(model, name):
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    assert i >= 0, name
    return i


def joint(model, name):
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    assert i >= 0, name
    return i


def random_q(robot, rng):
    lo = np.array([j.lower for leg in robot.legs for j in leg.joints])
    hi = np.array([j.upper for leg in robot.legs for j in leg.joints])
    return rng.uniform(lo, hi)


def set_joint_angles(model, data, q):
    """qpos by joint name, so an importer's joint order cannot hide a mismatch."""
    data.qpos[:] = 0.0
    for name, value in zip(JOINTS, q):
        data.qpos[model.jnt_qposadr[joint(model, name)]] = value
    mujoco.mj_kinematics(model, data)


def check_fk_agreement(robot, model, samples, seed):
    """Largest foot (vs LegKinematics.foot_body) and link (vs link_frames) disagreements, m and
    rotation-matrix entries, over random joint angles within the limits."""
    data = mujoco.MjData(model)
    kin = [LegKinematics.from_robot(robot, leg) for leg in robot.legs]
    rng = np.random.default_rng(seed)
    worst_foot = worst_pos = worst_rot = 0.0
    for _ in range(samples):
        q = random_q(robot, rng)
        set_joint_angles(model, data, q)
        poses = base_poses(robot, q)
        for i, leg in enumerate(robot.legs):
            foot = data.xpos[body(model, f"{leg.name}_foot")]
            worst_foot = max(worst_foot, float(np.max(np.abs(foot - kin[i].foot_body(*q[3 * i:3 * i + 3])))))
        for name in link_names(robot):
            b = body(model, name)
            pos, quat = poses[name]
            worst_pos = max(worst_pos, float(np.max(np.abs(data.xpos[b] - pos))))
            worst_rot = max(worst_rot, float(np.max(np.abs(data.xmat[b].reshape(3, 3) - quat_to_matrix(quat)))))
    return worst_foot, worst_pos, worst_rot


# --- the document ----------------------------------------------------------------------------


def test_urdf_is_well_formed_and_finite_with_the_robots_name():
    text = robot_urdf(ROBOT)
    root = ET.fromstring(text)
    assert root.tag == "robot" and root.get("name") == ROBOT.name
    low = text.lower()
    assert "nan" not in low and "inf" not in low


def test_links_and_joints_are_the_link_frames_tree():
    root = ET.fromstring(robot_urdf(ROBOT))
    assert [el.get("name") for el in root.findall("link")] == list(link_names(ROBOT))
    joints = root.findall("joint")
    assert len(joints) == 24
    tree = {el.find("child").get("link"): el.find("parent").get("link") for el in joints}
    for leg in LEG_NAMES:
        assert tree[f"{leg}_coxa"] == LINK_BASE
        assert tree[f"{leg}_femur"] == f"{leg}_coxa"
        assert tree[f"{leg}_tibia"] == f"{leg}_femur"
        assert tree[f"{leg}_foot"] == f"{leg}_tibia"
    revolute = [el.get("name") for el in joints if el.get("type") == "revolute"]
    assert sorted(revolute) == sorted(JOINTS)
    fixed = sorted(el.get("name") for el in joints if el.get("type") == "fixed")
    assert fixed == sorted(f"{leg}_foot" for leg in LEG_NAMES)


def test_joint_limits_effort_and_velocity_come_from_the_description():
    root = ET.fromstring(robot_urdf(ROBOT))
    by_name = {el.get("name"): el for el in root.findall("joint")}
    for leg in ROBOT.legs:
        for j, spec in enumerate(leg.joints):
            limit = by_name[f"{leg.name}_{spec.name}"].find("limit")
            assert float(limit.get("lower")) == spec.lower and float(limit.get("upper")) == spec.upper
            assert float(limit.get("effort")) == ROBOT.servo.stall_torque
            assert float(limit.get("velocity")) == ROBOT.servo.no_load_speed


def test_a_name_with_xml_characters_stays_well_formed():
    odd = dataclasses.replace(ROBOT, name='S&R "<2>"')
    assert ET.fromstring(robot_urdf(odd)).get("name") == 'S&R "<2>"'


def test_collision_radii_are_the_worlds():
    world = pytest.importorskip("hal.emulator.world")
    assert LINK_RADIUS == world.LINK_RADIUS


# --- loaded by MuJoCo ------------------------------------------------------------------------


def test_mujoco_loads_it_with_the_description_limits_axes_and_servo():
    model = load_urdf()
    assert model.njnt == N_JOINTS and model.nq == N_JOINTS
    for leg in ROBOT.legs:
        for j, spec in enumerate(leg.joints):
            k = joint(model, f"{leg.name}_{spec.name}")
            assert model.jnt_type[k] == mujoco.mjtJoint.mjJNT_HINGE
            assert model.jnt_limited[k]
            assert np.allclose(model.jnt_range[k], [spec.lower, spec.upper])
            assert np.allclose(model.jnt_axis[k], AXES[j])
            assert np.allclose(model.jnt_actfrcrange[k], [-ROBOT.servo.stall_torque, ROBOT.servo.stall_torque])
            assert model.dof_damping[model.jnt_dofadr[k]] == pytest.approx(ROBOT.servo.reflected_damping)
            assert model.dof_frictionloss[model.jnt_dofadr[k]] == pytest.approx(ROBOT.servo.reflected_friction)


def test_total_mass_is_the_descriptions():
    model = load_urdf()
    assert float(np.sum(model.body_mass)) == pytest.approx(ROBOT.total_mass, rel=1e-12)
    assert ROBOT.total_mass == pytest.approx(ROBOT.body_mass + 6 * sum(link.mass for link in ROBOT.links))


def test_feet_and_links_in_mujoco_match_the_gait_kinematics_at_random_angles():
    worst_foot, worst_pos, worst_rot = check_fk_agreement(ROBOT, load_urdf(), samples=300, seed=18)
    assert worst_foot < 1e-4  # 0.1 mm, the tolerance; found ~1e-16
    assert worst_foot < 1e-9 and worst_pos < 1e-9 and worst_rot < 1e-9


def test_fk_agreement_holds_for_another_description():
    """Not tuned to SCARAB's numbers: other lengths, mounts and yaws agree as well."""
    other = dataclasses.replace(
        ROBOT, coxa=Link(0.04, 0.02, 0.03), femur=Link(0.08, 0.03, 0.1), tibia=Link(0.11, 0.05, 0.07),
        legs=tuple(dataclasses.replace(leg, mount=(leg.mount[0] * 1.1, leg.mount[1], 0.005 * i), yaw=leg.yaw + 0.05 * i)
                   for i, leg in enumerate(ROBOT.legs)))
    model = load_urdf(other)
    assert max(check_fk_agreement(other, model, samples=50, seed=3)) < 1e-9
    assert float(np.sum(model.body_mass)) == pytest.approx(other.total_mass, rel=1e-12)


def test_joint_signs_are_the_design_convention_in_mujoco():
    """Independent of link_frames: from q = 0, +femur raises the LF tibia joint, +tibia swings
    the LF foot outward along the leg's yaw, +coxa turns it counter-clockwise."""
    model = load_urdf()
    data = mujoco.MjData(model)
    leg = ROBOT.leg("LF")
    outward = np.array([math.cos(leg.yaw), math.sin(leg.yaw), 0.0])

    def at(index, value, name):
        q = np.zeros(N_JOINTS)
        q[index] = value
        set_joint_angles(model, data, q)
        return data.xpos[body(model, name)].copy()

    assert at(1, 0.3, "LF_tibia")[2] > at(1, 0.0, "LF_tibia")[2] + 0.01
    assert (at(2, 0.3, "LF_foot") - at(2, 0.0, "LF_foot")) @ outward > 0.03
    foot = at(0, 0.3, "LF_foot") - np.array(leg.mount)
    assert math.atan2(foot[1], foot[0]) == pytest.approx(leg.yaw + 0.3)
    # q = 0: femur horizontal, tibia straight down
    zero = at(0, 0.0, "LF_foot")
    assert zero[2] == pytest.approx(leg.mount[2] - ROBOT.tibia.length)


def _inertia_in_body_frame(model, b):
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, model.body_iquat[b])
    r = r.reshape(3, 3)
    return r @ np.diag(model.body_inertia[b]) @ r.T


def test_inertials_are_the_mujoco_worlds():
    world_module = pytest.importorskip("hal.emulator.world")
    world = world_module.World(ROBOT).model
    urdf = load_urdf()
    pairs = [("trunk", LINK_BASE)] + [(name, name) for name in JOINTS]
    for w_name, u_name in pairs:
        w, u = body(world, w_name), body(urdf, u_name)
        assert urdf.body_mass[u] == pytest.approx(world.body_mass[w], rel=1e-9), u_name
        assert np.allclose(urdf.body_ipos[u], world.body_ipos[w], atol=1e-12), u_name
        inertia = _inertia_in_body_frame(urdf, u)
        assert np.allclose(inertia, _inertia_in_body_frame(world, w), rtol=1e-7, atol=1e-15), u_name


def test_geometry_is_the_trunk_box_link_cylinders_and_foot_spheres():
    model = load_urdf()
    feet = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]
    assert len(feet) == 12  # visual + collision per leg
    for g in feet:
        assert model.geom_size[g][0] == pytest.approx(ROBOT.foot_radius)
        assert np.allclose(model.geom_pos[g], [0, 0, -ROBOT.tibia.length])
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g]).endswith("_tibia")
    boxes = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(boxes) == 2 and np.allclose(model.geom_size[boxes[0]], np.array(ROBOT.body_size) / 2)
    cylinders = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER]
    assert len(cylinders) == 2 * N_JOINTS
    directions = {"coxa": (1, 0, 0), "femur": (1, 0, 0), "tibia": (0, 0, -1)}
    for g in cylinders:
        link = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g]).split("_")[1]
        j = JOINT_NAMES.index(link)
        length = ROBOT.links[j].length
        r = np.empty(9)
        mujoco.mju_quat2Mat(r, model.geom_quat[g])
        axis = r.reshape(3, 3)[:, 2]  # a cylinder lies along its own z
        assert np.allclose(np.abs(axis), np.abs(directions[link]), atol=1e-12)
        assert np.allclose(model.geom_pos[g], np.array(directions[link]) * length / 2, atol=1e-12)
        assert np.allclose(model.geom_size[g][:2], [LINK_RADIUS[j], length / 2])
