"""World variants: each structure a test reality can add does what it says to the physics, and
the default variant is the world as it was, bit for bit."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from gait.robot import load_robot
from hal.ax12 import RAD_PER_TICK
from hal.emulator.servo_model import MAX_TICK, PositionLoop, ServoModel
from hal.emulator.world import World, standing_pose
from hal.emulator.world_variant import FrictionLaw, PotSensor, VariantPhysics, WorldVariant

ROBOT = load_robot()


def _swing(world: World, ticks: int = 60) -> np.ndarray:
    """Swing every femur up 0.3 rad and back; the measured positions, one row per tick."""
    q0 = standing_pose(ROBOT)
    rows = []
    for k in range(ticks):
        goal = q0.copy()
        goal[1::3] += 0.3 * math.sin(math.pi * k / ticks)
        world.set_goals(goal)
        world.step(0.01)
        rows.append(world.measured())
    return np.array(rows)


def test_the_default_variant_is_the_plain_world_bit_for_bit():
    plain, default = World(ROBOT, block=True), World(ROBOT, block=True, variant=WorldVariant())
    assert default._physics is None
    np.testing.assert_array_equal(_swing(plain), _swing(default))
    np.testing.assert_array_equal(plain.true_positions(), default.true_positions())


def test_a_pd_loop_drives_proportionally_and_adds_its_d_term_as_damping():
    loop = PositionLoop("pd", kp=0.02, kd=0.01, deadband=1)
    s = ServoModel(ROBOT.servo, 1, loop=loop)
    s.torque_enable[:] = 1
    s.latch()
    e = np.array([0, 1, 2, 11, 200, -11])
    duty = loop.duty(e, 1, 1, 32, 32, 32, MAX_TICK)
    np.testing.assert_allclose(duty, [0, 0, 0.02, 0.2, 1.0, -0.2])
    plain = ServoModel(ROBOT.servo, 1)
    plain.torque_enable[:] = 1
    plain.latch()
    extra = s.motor_line()[1][0] - plain.motor_line()[1][0]
    assert extra == pytest.approx(s.motor.drive_gain * 0.01 * s.voltage[0])
    with pytest.raises(ValueError, match="kp > 0"):
        PositionLoop("pd", kp=0.0)


def test_a_pd_loop_walks_the_femurs_differently_from_the_compliance_curve():
    pd = World(ROBOT, block=True, variant=WorldVariant(loop=PositionLoop("pd", kp=0.05, kd=0.0)))
    plain = World(ROBOT, block=True)
    assert np.abs(_swing(pd) - _swing(plain)).max() > 2 * RAD_PER_TICK


def _hinge(frictionloss: float):
    xml = f"""<mujoco><option timestep="0.001" gravity="0 0 0"/><worldbody><body>
      <joint name="j" type="hinge" axis="0 0 1" frictionloss="{frictionloss}" armature="0.0067"/>
      <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0.1"/></body></worldbody>
      <actuator><motor joint="j"/></actuator></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def _run(physics, m, d, torque: float, steps: int) -> None:
    d.ctrl[0] = torque
    for _ in range(steps):
        physics.before_step()
        mujoco.mj_step(m, d)


def test_stribeck_friction_holds_at_rest_above_the_running_level_and_runs_at_it():
    coulomb = 0.05
    law = WorldVariant(friction=FrictionLaw("stribeck", static_ratio=2.0, stribeck_speed=0.1))
    m, d = _hinge(coulomb)
    physics = VariantPhysics(law, m, d, np.array([0]), 12.0)
    _run(physics, m, d, 1.5 * coulomb, 300)  # between the running and the breakaway level
    assert abs(d.qpos[0]) < 1e-3
    m2, d2 = _hinge(coulomb)
    plain = VariantPhysics(WorldVariant(), m2, d2, np.array([0]), 12.0)
    _run(plain, m2, d2, 1.5 * coulomb, 300)
    assert abs(d2.qpos[0]) > 0.05  # Coulomb alone lets it go
    # Spinning fast, the net friction is the running level: a torque a little above it speeds up.
    d.qvel[0] = 5.0
    _run(physics, m, d, 1.1 * coulomb, 50)
    assert d.qvel[0] > 5.0


def test_load_dependent_friction_follows_the_motor_torque():
    coulomb = 0.05
    m, d = _hinge(coulomb)
    physics = VariantPhysics(WorldVariant(friction=FrictionLaw("load", load_coefficient=0.2)), m, d, np.array([0]), 12.0)
    _run(physics, m, d, 0.5, 2)
    assert m.dof_frictionloss[0] == pytest.approx(coulomb + 0.2 * 0.5)


def test_the_pot_reads_off_linear_and_noisy_and_the_servo_loop_sees_the_same_reading():
    amplitude = 3 * RAD_PER_TICK
    bent = World(ROBOT, block=True, variant=WorldVariant(sensor=PotSensor(amplitude=amplitude, period=0.7, seed=3)))
    _swing(bent, 30)
    off = bent.measured() - bent.true_positions()
    assert np.abs(off).max() > amplitude / 2
    assert np.abs(off).max() < amplitude + RAD_PER_TICK
    # The loop holds the *reading* at the goal, so the true angle sits off the goal by the bend.
    noisy = World(ROBOT, block=True, variant=WorldVariant(sensor=PotSensor(noise=RAD_PER_TICK, seed=4)))
    readings = []
    for _ in range(40):
        noisy.step(0.01)
        readings.append(noisy.measured())
    assert np.ptp(np.array(readings), axis=0).max() >= 2 * RAD_PER_TICK


def test_gear_play_is_backlash_on_every_joint():
    w = World(ROBOT, block=True, variant=WorldVariant(gear_play=0.01))
    assert w._has_play.all()
    np.testing.assert_allclose(w.modifications.backlash, 0.01)


def test_the_supply_sags_under_load_and_recovers():
    w = World(ROBOT, block=True, variant=WorldVariant(supply_resistance=1.0))
    v0 = ROBOT.servo.supply_voltage
    goal = standing_pose(ROBOT)
    goal[1::3] += 0.6  # every femur far from its goal: the servos draw current
    w.set_goals(goal)
    for _ in range(10):
        w.step(0.01)
    assert w.servos.voltage[0] < v0 - 0.1
    sagged = float(w.servos.voltage[0])
    for _ in range(300):
        w.step(0.01)
    assert w.servos.voltage[0] > sagged  # settled at the goal, the current has fallen


@pytest.mark.parametrize("bad", [dict(gear_play=-0.1), dict(gear_play=1.0), dict(supply_resistance=-1.0)])
def test_an_impossible_variant_is_refused_by_name(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        WorldVariant(**bad)


def test_a_variant_round_trips_through_its_dict():
    v = WorldVariant(loop=PositionLoop("pd", kp=0.03, kd=0.01), friction=FrictionLaw("stribeck", 2.0, 0.2),
                     sensor=PotSensor(0.004, 0.9, 0.001, 5), gear_play=0.004, supply_resistance=0.3)
    assert WorldVariant.from_dict(v.as_dict()) == v
    assert not v.is_default and WorldVariant().is_default
