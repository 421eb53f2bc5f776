"""The effect vocabulary (DESIGN 5.3): parsing, validation, and that each effect moves a joint."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from gait.kinematics import robot_kinematics
from gait.robot import load_robot
from hal.emulator.effects import KINDS, Effect, format_effect, parse_effect
from hal.emulator.world import World

ROBOT = load_robot()
STAND_Q = np.concatenate([k.ik((0.165, 0.0, -0.100)) for k in robot_kinematics(ROBOT)])

GOOD = [
    "payload:tibia:+0.031",
    "payload:LF.tibia:-0.012,0.05",
    "spring:femur:0.4",
    "spring:LF.femur:0.4,0.2",
    "backlash:LF.tibia:0.02",
    "coulomb_friction:all:0.05",
    "viscous_friction:RM.coxa:0.1",
    "gain:all:0.8",
    "torque_limit:tibia:0.5",
    "delay:all:0.02",
    "offset:LR.femur:-0.03",
    "reading_offset:RF.tibia:0.04",
]


# --- grammar -----------------------------------------------------------------------------


@pytest.mark.parametrize("spec", GOOD)
def test_specs_round_trip_and_describe_themselves(spec):
    effect = parse_effect(spec)
    assert parse_effect(format_effect(effect)) == effect
    assert format_effect(parse_effect(format_effect(effect))) == format_effect(effect)
    text = effect.describe()
    assert text.startswith(effect.effect.replace("_", " ").split()[0]) and len(text) > 15


def test_every_effect_kind_is_covered():
    assert {parse_effect(s).effect for s in GOOD} == set(KINDS)


def test_sites_resolve_to_joints():
    assert parse_effect("gain:tibia:0.5").joint_indices() == (2, 5, 8, 11, 14, 17)
    assert parse_effect("gain:RF.coxa:0.5").joint_indices() == (9,)
    assert parse_effect("gain:all:0.5").joint_indices() == tuple(range(18))
    assert parse_effect("payload:tibia:0.01").payload_position(ROBOT) == ROBOT.tibia.com


@pytest.mark.parametrize(
    "spec, message",
    [
        ("magnet:tibia:1", "unknown effect 'magnet'"),
        ("payload:tibia", "EFFECT:SITE:P1"),
        ("payload:all:0.01", "must be a link"),
        ("payload:knee:0.01", "unknown link 'knee'"),
        ("spring:XX.femur:0.1", "unknown leg 'XX'"),
        ("delay:tibia:0.01", "site must be 'all'"),
        ("spring:femur:0.1,0.2,0.3", "expected 1 or 2 parameter"),
        ("backlash:tibia:0.01,0.02", "expected 1 parameter"),
        ("gain:all:abc", r"parameter 1 \('abc'\) is not a number"),
        ("gain:all:nan", "must be finite"),
        ("torque_limit:all:inf", "must be finite"),
        ("payload:tibia:-0.062", "mass"),
        ("payload:tibia:0.01,0.5", "outside the tibia"),
        ("backlash:tibia:0", "free play"),
        ("spring:femur:-1", "stiffness"),
        ("torque_limit:all:0", "> 0"),
        ("coulomb_friction:all:-1", "negative"),
        ("delay:all:5", "delay"),
    ],
)
def test_impossible_specs_get_a_clear_error(spec, message):
    with pytest.raises(ValueError, match=message) as exc:
        parse_effect(spec)
    assert spec in str(exc.value)


def test_direct_construction_is_validated_too():
    with pytest.raises(ValueError, match="unknown effect"):
        Effect("wobble", "all", (1.0,))
    with pytest.raises(ValueError, match="mass"):
        World(ROBOT, block=True, effects=[Effect("payload", "tibia", (-0.05,)), Effect("payload", "tibia", (-0.05,))])


# --- each effect changes the motion ------------------------------------------------------


def _goal(t: float) -> np.ndarray:
    k = np.arange(18)
    return STAND_Q + 0.35 * np.sin(2 * math.pi * 0.8 * t + 0.5 * k)


def _trajectory(effects, seconds=1.5):
    world = World(ROBOT, block=True, effects=[parse_effect(e) for e in effects])
    world.reset(STAND_Q, 0.30)
    true, measured = [], []
    for i in range(int(seconds / 0.01)):
        world.set_goals(_goal(i * 0.01))
        world.step()
        true.append(world.true_positions())
        measured.append(world.measured())
    return np.array(true), np.array(measured)


@pytest.fixture(scope="module")
def vanilla():
    return _trajectory([])


def _rmse(a, b):
    return np.sqrt(((a - b) ** 2).mean(axis=0))


@pytest.mark.parametrize(
    "spec, joint",
    [
        ("payload:LF.tibia:0.15,0.13", 1),
        ("spring:LF.femur:0.6", 1),
        ("backlash:LF.tibia:0.06", 2),
        ("coulomb_friction:LF.femur:0.15", 1),
        ("viscous_friction:LF.coxa:0.5", 0),
        ("gain:LF.tibia:0.4", 2),
        ("torque_limit:LF.coxa:0.2", 0),
        ("delay:all:0.03", 0),
        ("offset:LF.coxa:0.05", 0),
    ],
)
def test_each_effect_measurably_changes_the_joint_motion(vanilla, spec, joint):
    true, measured = _trajectory([spec])
    change = _rmse(true, vanilla[0])
    assert change[joint] > 0.01, f"{spec}: RMSE {change[joint]:.4f} rad"
    if not spec.startswith("delay"):
        untouched = [j for j in range(3, 18)]  # other legs are not modified (and barely coupled)
        assert change[untouched].max() < 0.3 * change[joint]


def test_offset_shows_in_the_reading_not_in_the_tracking(vanilla):
    true, measured = _trajectory(["offset:LF.coxa:0.05"])
    # The servo regulates its (offset) reading onto the goal: the link runs 0.05 rad short.
    assert np.mean(true[50:, 0] - vanilla[0][50:, 0]) == pytest.approx(-0.05, abs=0.006)
    assert np.mean(measured[50:, 0] - vanilla[1][50:, 0]) == pytest.approx(0.0, abs=0.006)


def test_a_reading_offset_shows_in_the_reading_and_not_in_the_link(vanilla):
    """The other meaning of an offset: the host reads the angle shifted, the servo's loop holds
    the true one, so at rest the reading sits off the goal by the offset (issue 15, item 3)."""
    true, measured = _trajectory(["reading_offset:LF.coxa:0.05"])
    assert np.mean(true[50:, 0] - vanilla[0][50:, 0]) == pytest.approx(0.0, abs=0.006)
    assert np.mean(measured[50:, 0] - vanilla[1][50:, 0]) == pytest.approx(0.05, abs=0.006)
    world = World(ROBOT, block=True, effects=[parse_effect("reading_offset:LF.coxa:0.05")])
    assert world.servos.reading_offset[0] == pytest.approx(0.05) and world.servos.encoder_offset[0] == 0.0


def test_effects_go_into_the_generated_model():
    world = World(ROBOT, block=True, effects=[
        parse_effect("payload:LF.tibia:0.031"),
        parse_effect("spring:femur:0.4,0.1"),
        parse_effect("coulomb_friction:RR.coxa:0.05"),
        parse_effect("viscous_friction:RR.coxa:0.1"),
        parse_effect("gain:all:0.8"),
        parse_effect("torque_limit:tibia:0.5"),
        parse_effect("delay:all:0.02"),
        parse_effect("offset:LR.femur:-0.03"),
    ])
    m = world.model
    body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
    joint = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
    assert m.body_mass[body("LF_tibia")] == pytest.approx(ROBOT.tibia.mass + 0.031)
    assert m.body_mass[body("LM_tibia")] == pytest.approx(ROBOT.tibia.mass)
    assert m.jnt_stiffness[joint("RM_femur")] == pytest.approx(0.4)
    assert m.qpos_spring[m.jnt_qposadr[joint("RM_femur")]] == pytest.approx(0.1)
    rr = m.jnt_dofadr[joint("RR_coxa")]
    assert m.dof_frictionloss[rr] == pytest.approx(ROBOT.servo.reflected_friction + 0.05)
    assert m.dof_damping[rr] == pytest.approx(ROBOT.servo.reflected_damping + 0.1)
    s = world.servos
    assert np.allclose(s.torque_gain, 0.8)
    assert np.allclose(s.torque_cap[2::3], 0.5) and np.isinf(s.torque_cap[0::3]).all()
    assert np.all(s.goal_delay == 20)
    assert s.encoder_offset[7] == pytest.approx(-0.03)


def test_backlash_adds_free_play_between_motor_and_link():
    # The coxa swings the leg in the horizontal plane: no gravity holds the link to one side.
    world = World(ROBOT, block=True, effects=[parse_effect("backlash:LF.coxa:0.06")])
    m = world.model
    play = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "LF_coxa_play")
    assert play >= 0 and np.allclose(m.jnt_range[play], [-0.03, 0.03])
    world.reset(STAND_Q, 0.30)
    spread = []
    for i in range(200):
        goal = STAND_Q.copy()
        goal[0] += 0.3 * math.sin(2 * math.pi * i * 0.01)
        world.set_goals(goal)
        world.step()
        spread.append(world.data.qpos[m.jnt_qposadr[play]])
        # The potentiometer reads the link (motor + play), not the motor.
        link = world.data.qpos[m.jnt_qposadr[play] - 1] + spread[-1]
        assert world.true_positions()[0] == pytest.approx(link)
    # The link reaches both ends of the play as the motion reverses.
    assert min(spread) < -0.025 and max(spread) > 0.025


@pytest.mark.parametrize("rest", [-1.0, -0.5, 0.3])
def test_a_band_on_a_joint_with_play_pulls_towards_its_rest_angle(rest):
    # With play the band acts on the link (a tendon over motor + play); a tendon rest length of
    # exactly -1 is MuJoCo's "take it from qpos0", and Table 3's bands rest at -1 rad.
    band = parse_effect(f"spring:LF.tibia:0.2,{rest}")
    for effects in ([band], [band, parse_effect("backlash:LF.tibia:0.01")]):
        world = World(ROBOT, block=True, effects=effects)
        m, d = world.model, world.data
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "LF_tibia")
        tibia = m.jnt_dofadr[joint]
        for q in (rest - 0.2, rest + 0.2):
            d.qpos[:] = m.qpos0
            d.qpos[m.jnt_qposadr[joint]] = q
            mujoco.mj_forward(m, d)
            # the band's torque on the link: k (rest - q), the same with and without play
            assert d.qfrc_spring[tibia] == pytest.approx(0.2 * (rest - q), abs=1e-9), (len(effects), q)
