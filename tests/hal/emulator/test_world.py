"""The MuJoCo world: generated model, servo-driven joints, contacts, terrains, bench."""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from gait.kinematics import robot_kinematics
from gait.robot import LEG_NAMES, load_robot
from hal.ax12 import RAD_PER_TICK, JointMap
from hal.emulator.bench import SCHEMA, bench_world
from hal.ax12 import quantize_slope
from hal.emulator.terrain import Flat, Obstacle, Rough, Steps, parse_terrain
from hal.emulator.world import World

ROBOT = load_robot()
KIN = robot_kinematics(ROBOT)
STAND_FOOT = (0.165, 0.0, -0.100)  # leg frame
STAND_Q = np.concatenate([k.ik(STAND_FOOT) for k in KIN])
STAND_HEIGHT = 0.100 + ROBOT.foot_radius + 0.003  # foot spheres just clear of the floor


def random_q(rng, robot=ROBOT):
    jm = JointMap.from_robot(robot)
    return rng.uniform(jm.lower * 0.9, jm.upper * 0.9)


def feet_in_body(world: World) -> np.ndarray:
    r, p = world.trunk_rotation(), world.trunk_position()
    return (world.feet_world() - p) @ r


@pytest.fixture(scope="module")
def block_world():
    return World(ROBOT, block=True)


# --- the generated model -----------------------------------------------------------------


@pytest.mark.parametrize("block", [True, False])
def test_model_feet_match_the_kinematics_for_random_joint_angles(block):
    world = World(ROBOT, block=block)
    rng = np.random.default_rng(1)
    for _ in range(25):
        q = random_q(rng)
        world.reset(q, 0.5, body_xy=(0.3, -0.2), yaw=0.7)
        got = feet_in_body(world)
        for i, k in enumerate(KIN):
            assert np.allclose(got[i], k.fk_body(q[3 * i:3 * i + 3]), atol=1e-6), LEG_NAMES[i]
        assert np.allclose(world.true_positions(), q, atol=1e-12)
        assert world.trunk_yaw() == pytest.approx(0.7)


def test_model_is_generated_from_the_description():
    longer = dataclasses.replace(ROBOT, tibia=dataclasses.replace(ROBOT.tibia, length=0.150))
    world = World(longer, block=True)
    q = STAND_Q.copy()
    world.reset(q, 0.4)
    kin = robot_kinematics(longer)[0]
    assert np.allclose(feet_in_body(world)[0], kin.fk_body(q[:3]), atol=1e-6)
    m = world.model
    assert m.nu == 18 and m.nbody == 1 + 1 + 18
    assert np.isclose(m.body_mass[1:].sum(), longer.total_mass)
    assert np.allclose(m.dof_armature, ROBOT.servo.reflected_inertia)
    assert np.allclose(m.dof_damping, ROBOT.servo.reflected_damping)
    assert np.allclose(m.dof_frictionloss, ROBOT.servo.reflected_friction)


def test_free_trunk_has_a_free_joint_and_the_block_none():
    assert World(ROBOT).model.nq == 7 + 18
    assert World(ROBOT, block=True).model.nq == 18


def test_bad_joint_vectors_are_rejected(block_world):
    with pytest.raises(ValueError, match="shape"):
        block_world.set_goals(np.zeros(17))
    with pytest.raises(ValueError, match="non-finite"):
        block_world.set_goals(np.full(18, np.nan))


# --- servos in the world -----------------------------------------------------------------


def test_block_mode_legs_track_the_goal_within_the_compliance_curve(block_world):
    world = block_world
    world.reset(STAND_Q, 0.30)
    for _ in range(100):
        world.step()
    s = world.servos
    error = np.abs(s.goal - s.present_position)
    margin, slope = s.cw_margin, quantize_slope(s.cw_slope)
    # The servos are loaded by gravity and their friction only: well under 20 % of full drive.
    assert np.all(error <= margin + 0.2 * slope + 1)
    # Steady state sits where the compliance curve delivers the torque it needs.
    p = s.punch / 1023
    expected = np.where(np.abs(s.present_load) > 0, margin + slope * (np.abs(s.present_load) - p) / (1 - p), error)
    assert np.all(np.abs(error - expected) <= 1.0)
    assert not world.contacts().any() and not world.trunk_on_ground()


def test_step_response_time_constant_and_quantised_measurement(block_world):
    world = block_world
    world.reset(STAND_Q, 0.30)
    world.step(0.2)
    start = world.true_positions()[2]  # LF tibia
    goal = STAND_Q.copy()
    goal[2] += 0.4
    world.set_goals(goal)
    true, measured = [], []
    for _ in range(400):
        world.step(0.001)
        true.append(world.true_positions()[2])
        measured.append(world.measured()[2])
    true, measured = np.array(true), np.array(measured)
    t63 = (np.argmax(true - start >= 0.63 * 0.4) + 1) * 0.001
    assert 0.02 < t63 < 0.15
    assert abs(true[-1] - goal[2]) < 3 * RAD_PER_TICK
    ticks = (measured - ROBOT.legs[0].joints[2].offset) / RAD_PER_TICK
    assert np.allclose(ticks, np.round(ticks), atol=1e-9)  # whole ticks only
    assert np.all(np.abs(measured - true) <= 0.5 * RAD_PER_TICK + 1e-9)
    assert np.any(measured != true)
    assert set(np.round(np.diff(ticks)).astype(int)) <= {-2, -1, 0, 1, 2}


def test_torque_off_lets_a_leg_fall_under_gravity(block_world):
    world = block_world
    q = STAND_Q.copy()
    q[1], q[2] = 0.6, 1.5  # LF femur raised, tibia stretched out: the largest gravity moment
    world.reset(q, 0.30)
    world.step(0.5)
    held = world.true_positions()[1]
    assert held == pytest.approx(0.6, abs=0.05)
    world.set_torque(False)
    world.step(0.2)
    assert world.velocities()[1] < -0.05
    world.step(1.3)
    # Slowly: the reflected gear friction (0.06 N*m, 0.2 N*m*s/rad) nearly holds the leg.
    assert world.true_positions()[1] < held - 0.1
    assert np.all(world.servos.torque == 0.0)


def test_robot_stands_on_flat_ground_with_contacts():
    world = World(ROBOT)
    world.reset(STAND_Q, STAND_HEIGHT)
    heights = []
    for _ in range(200):
        world.step()
        heights.append(world.trunk_position()[2])
    assert min(heights) > 0.07
    assert world.contacts().all()
    assert not world.trunk_on_ground()
    assert world.trunk_tilt() < 0.02
    feet = world.feet_world()
    assert np.allclose(feet[:, 2], ROBOT.foot_radius, atol=0.003)


def test_torque_off_drops_the_trunk_on_the_ground():
    world = World(ROBOT)
    world.reset(STAND_Q, STAND_HEIGHT)
    world.step(0.3)
    world.set_torque(False)
    for _ in range(200):
        world.step()
    assert world.trunk_on_ground()
    assert world.trunk_position()[2] < 0.04


def test_a_lifted_leg_reports_no_contact():
    world = World(ROBOT)
    world.reset(STAND_Q, STAND_HEIGHT)
    world.step(0.3)
    goal = STAND_Q.copy()
    goal[4] += 0.5  # LM femur up
    world.set_goals(goal)
    world.step(0.3)
    world.step()  # contacts() covers the last step() only
    assert list(world.contacts()) == [True, False, True, True, True, True]


# --- terrains ----------------------------------------------------------------------------


def _ray_height(world: World, x: float, y: float) -> float:
    geom = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(world.model, world.data, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
    return 1.0 - dist


@pytest.mark.parametrize("terrain", [Rough(seed=3), Steps(0.04, count=3), Obstacle(0.8, 0.3, 0.2, 0.4, 0.05)],
                         ids=["rough", "steps", "obstacle"])
def test_height_at_matches_the_collision_surface(terrain):
    world = World(ROBOT, terrain=terrain, block=True)  # the block keeps the robot out of the rays' way
    world.reset(STAND_Q, 3.0)
    rng = np.random.default_rng(0)
    for _ in range(300):
        x, y = rng.uniform(-1.0, 6.0), rng.uniform(-1.2, 1.2)
        assert _ray_height(world, x, y) == pytest.approx(terrain.height_at(x, y), abs=1e-5)


def test_rough_terrain_is_reproducible_bounded_and_clear_at_the_start():
    a, b, c = Rough(seed=5), Rough(seed=5), Rough(seed=6)
    assert np.array_equal(a.heights(), b.heights())
    assert not np.array_equal(a.heights(), c.heights())
    h = a.heights()
    assert np.abs(h).max() == pytest.approx(a.amplitude, rel=0.05)
    assert np.abs(h).max() <= a.amplitude + 1e-12
    for angle in np.linspace(0, 2 * math.pi, 16):
        r = a.clear_radius * 0.99
        assert a.height_at(r * math.cos(angle), r * math.sin(angle)) == 0.0
    assert a.x_max >= 6.5 and a.x_min <= -0.5  # room for a 6 m walk in +x
    assert math.isnan(a.height_at(a.x_max + 1.0, 0.0))
    # Bumps of roughly `feature` size: neighbouring samples a feature apart are weakly related.
    lag = int(a.feature / a.spacing)
    far = h[:, 40:]
    corr = np.corrcoef(far[:, :-lag].ravel(), far[:, lag:].ravel())[0, 1]
    assert 0.0 < corr < 0.9


def test_robot_stands_on_rough_terrain():
    world = World(ROBOT, terrain=Rough(seed=1))
    world.reset(STAND_Q, STAND_HEIGHT + 0.01)
    world.step(1.0)
    assert world.trunk_position()[2] > 0.07 and world.contacts().sum() >= 5


def test_steps_staircase_heights():
    steps = Steps(0.05, run=0.3, first=0.3, count=3)
    assert steps.height_at(0.1, 0) == 0.0
    assert steps.height_at(0.45, 0) == pytest.approx(0.05)
    assert steps.height_at(0.95, 0) == pytest.approx(0.15)
    assert steps.height_at(2.5, 0) == pytest.approx(0.15)  # landing
    with pytest.raises(ValueError, match="height"):
        Steps(-0.01)


def test_parse_terrain():
    assert parse_terrain("flat", 0) == Flat()
    assert isinstance(parse_terrain("steps", 0), Steps)
    assert parse_terrain("rough", 7) == Rough(seed=7)
    with pytest.raises(ValueError, match="unknown terrain 'lava'"):
        parse_terrain("lava", 0)


# --- bench -------------------------------------------------------------------------------


def test_bench_reports_a_real_time_factor():
    result = bench_world(seconds=0.3, runs=2)
    assert result["schema"] == SCHEMA
    assert result["real_time_factor"] > 0 and len(result["runs"]) == 2
    assert result["physics_timestep"] == 0.001 and result["joints"] == 18
    assert {"platform", "cpu_count", "python", "mujoco"} <= set(result["machine"])
    profile = result["runs"][0]["mujoco"]  # where MuJoCo's own timers put the stepping
    assert profile["step_us"] > profile["collision_us"] > 0 and profile["constraint_us"] > 0
    assert 0 < profile["share_of_wall"] < 1
    assert profile["contacts_per_step"] > 0 and profile["rows_per_step"] > profile["contacts_per_step"]


# --- alarms in the world -----------------------------------------------------------------


def test_pushing_against_a_joint_stop_overloads_and_shuts_the_servo_down():
    world = World(ROBOT, block=True)
    world.reset(STAND_Q, 0.30)
    goal = STAND_Q.copy()
    goal[0] = 2.0  # far beyond the coxa limit of 0.9 rad: a saturated stall at the stop
    world.set_goals(goal)
    world.step(0.8)
    assert world.servos.torque_limit[0] == 1023
    for _ in range(60):
        world.step()
    s = world.servos
    assert s.error[0] & 0x20 and s.torque_limit[0] == 0
    assert s.torque_limit[1:].min() == 1023 and not (s.error[1:] & 0x20).any()


def test_a_forced_stall_overheats_and_shuts_down():
    world = World(ROBOT, block=True)  # its own world: the alarm mask is EEPROM and persists
    world.reset(STAND_Q, 0.30)
    s = world.servos
    s.alarm_shutdown[0] = 0x04  # overheat only, so the overload alarm does not stop it first
    s.temperature[0] = 68.0
    goal = STAND_Q.copy()
    goal[0] = 2.0
    world.set_goals(goal)
    for _ in range(600):
        world.step()
        if s.torque_limit[0] == 0:
            break
    assert s.torque_limit[0] == 0 and s.error[0] & 0x04 and s.temperature[0] > 70
    assert 1.0 < world.time < 6.0  # ~0.68 K/s at a full stall on 11.1 V
