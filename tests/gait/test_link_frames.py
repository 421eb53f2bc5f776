"""Link frames (gait.link_frames): names, order, and agreement with the DESIGN 4 kinematics."""
import dataclasses
import math

import numpy as np
import pytest

from gait.kinematics import LegKinematics
from gait.link_frames import (LINK_BASE, LinkFrames, LinkTransform, base_poses, frames_of, link_names,
                              link_transforms, quat_rotate)
from gait.robot import LEG_NAMES, N_JOINTS, Link, load_robot

from conftest import quat_to_matrix

ROBOT = load_robot()


def random_q(robot, rng):
    lo = np.array([j.lower for leg in robot.legs for j in leg.joints])
    hi = np.array([j.upper for leg in robot.legs for j in leg.joints])
    return rng.uniform(lo, hi)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_about_minus_y(a):
    """Rotation by a about -y: x tilts up toward +z for a > 0."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, -s], [0, 1.0, 0], [s, 0, c]])


def test_link_names_are_base_then_each_legs_four_links_in_leg_order():
    names = link_names(ROBOT)
    assert names[0] == LINK_BASE == "base_link"
    assert names[1:] == tuple(f"{leg}_{link}" for leg in LEG_NAMES for link in ("coxa", "femur", "tibia", "foot"))
    assert len(names) == 25 and len(set(names)) == 25


def test_transforms_form_the_tree_in_contract_order():
    ts = link_transforms(ROBOT, np.zeros(N_JOINTS))
    assert len(ts) == 24 and all(isinstance(t, LinkTransform) for t in ts)
    expected = []
    for leg in LEG_NAMES:
        expected += [("base_link", f"{leg}_coxa"), (f"{leg}_coxa", f"{leg}_femur"),
                     (f"{leg}_femur", f"{leg}_tibia"), (f"{leg}_tibia", f"{leg}_foot")]
    assert [(t.parent, t.child) for t in ts] == expected
    assert [t.child for t in ts] == list(link_names(ROBOT)[1:])
    with pytest.raises(AttributeError):
        ts[0].parent = "x"


def test_transforms_are_plain_floats_and_unit_quaternions():
    ts = link_transforms(ROBOT, random_q(ROBOT, np.random.default_rng(0)))
    for t in ts:
        assert len(t.translation) == 3 and len(t.rotation) == 4
        assert all(type(v) is float for v in (*t.translation, *t.rotation))
        assert math.isclose(sum(v * v for v in t.rotation), 1.0, abs_tol=1e-12)


def test_foot_origin_equals_the_design_forward_kinematics_at_random_angles():
    kin = [LegKinematics.from_robot(ROBOT, leg) for leg in ROBOT.legs]
    rng = np.random.default_rng(18)
    worst = 0.0
    for _ in range(500):
        q = random_q(ROBOT, rng)
        poses = base_poses(ROBOT, q)
        for i, leg in enumerate(LEG_NAMES):
            expected = kin[i].foot_body(*q[3 * i:3 * i + 3])
            worst = max(worst, float(np.max(np.abs(np.subtract(poses[f"{leg}_foot"][0], expected)))))
    assert worst < 1e-9


def test_every_link_frame_matches_rotation_matrices_built_from_the_convention():
    """An independent construction (matrices, not quaternions) of each frame's pose."""
    rng = np.random.default_rng(4)
    a_c, a_f, a_t = (link.length for link in ROBOT.links)
    for _ in range(50):
        q = random_q(ROBOT, rng)
        poses = base_poses(ROBOT, q)
        for i, leg in enumerate(ROBOT.legs):
            tc, tf, tt = q[3 * i:3 * i + 3]
            r_coxa = rot_z(leg.yaw + tc)
            r_femur = r_coxa @ rot_about_minus_y(tf)
            r_tibia = r_femur @ rot_about_minus_y(tt)
            p_coxa = np.array(leg.mount)
            p_femur = p_coxa + r_coxa @ [a_c, 0, 0]
            p_tibia = p_femur + r_femur @ [a_f, 0, 0]
            p_foot = p_tibia + r_tibia @ [0, 0, -a_t]
            for link, p, r in (("coxa", p_coxa, r_coxa), ("femur", p_femur, r_femur),
                               ("tibia", p_tibia, r_tibia), ("foot", p_foot, r_tibia)):
                pos, quat = poses[f"{leg.name}_{link}"]
                assert np.allclose(pos, p, atol=1e-12), (leg.name, link)
                assert np.allclose(quat_to_matrix(quat), r, atol=1e-12), (leg.name, link)


def test_signs_follow_the_design_convention():
    """+coxa turns the leg counter-clockwise, +femur lifts the femur tip, +tibia swings the
    foot outward, the tibia hangs straight down at zero (all on LF, from q = 0)."""
    base = np.zeros(N_JOINTS)
    zero = base_poses(ROBOT, base)
    leg = ROBOT.leg("LF")
    a_t = ROBOT.tibia.length
    tib0, foot0 = np.array(zero["LF_tibia"][0]), np.array(zero["LF_foot"][0])
    assert np.allclose(foot0 - tib0, [0, 0, -a_t])
    outward = np.array([math.cos(leg.yaw), math.sin(leg.yaw), 0.0])

    q = base.copy()
    q[0] = 0.2
    foot = np.array(base_poses(ROBOT, q)["LF_foot"][0]) - np.array(leg.mount)
    assert math.atan2(foot[1], foot[0]) == pytest.approx(leg.yaw + 0.2)
    q = base.copy()
    q[1] = 0.2
    assert base_poses(ROBOT, q)["LF_tibia"][0][2] > tib0[2] + 0.01
    q = base.copy()
    q[2] = 0.2
    assert (np.array(base_poses(ROBOT, q)["LF_foot"][0]) - foot0) @ outward > 0.02


def test_numpy_and_list_inputs_agree_and_a_wrong_length_is_refused():
    q = random_q(ROBOT, np.random.default_rng(1))
    assert link_transforms(ROBOT, q) == link_transforms(ROBOT, list(map(float, q)))
    with pytest.raises(ValueError, match="18 joint angles"):
        link_transforms(ROBOT, np.zeros(17))


def test_constants_are_cached_per_robot_object_and_follow_a_changed_description():
    assert frames_of(ROBOT) is frames_of(ROBOT)
    longer = dataclasses.replace(ROBOT, tibia=Link(0.150, 0.05, 0.062),
                                 legs=tuple(dataclasses.replace(leg, mount=(leg.mount[0], leg.mount[1], 0.01),
                                                                yaw=leg.yaw + 0.1) for leg in ROBOT.legs))
    assert frames_of(longer) is not frames_of(ROBOT)
    q = random_q(longer, np.random.default_rng(2))
    poses = base_poses(longer, q)
    for i, leg in enumerate(longer.legs):
        expected = LegKinematics.from_robot(longer, leg).foot_body(*q[3 * i:3 * i + 3])
        assert np.allclose(poses[f"{leg.name}_foot"][0], expected, atol=1e-12)
    assert isinstance(frames_of(longer), LinkFrames)


def test_quat_rotate_is_the_rotation_matrix():
    rng = np.random.default_rng(3)
    for _ in range(20):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        v = rng.normal(size=3)
        assert np.allclose(quat_rotate(tuple(quat), tuple(v)), quat_to_matrix(quat) @ v, atol=1e-12)


def test_transforms_are_immutable():
    t = link_transforms(ROBOT, random_q(ROBOT, np.random.default_rng(5)))[1]
    with pytest.raises(AttributeError):
        t.rotation = (0.0, 0.0, 0.0, 1.0)
