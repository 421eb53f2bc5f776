"""The AX-12A firmware/motor emulation on its own, against a simple Python plant."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gait.robot import LEG_NAMES, load_robot
from hal import ax12
from hal.ax12 import RAD_PER_TICK, JointMap
from hal.emulator.servo_model import (
    AMBIENT,
    ERR_OVERHEAT,
    ERR_OVERLOAD,
    ERR_VOLTAGE,
    MotorConstants,
    ServoModel,
    compliance_duty,
    quantize_slope,
)

ROBOT = load_robot()
SERVO = ROBOT.servo
DT = 0.001


class Plant:
    """J qdd = tau - B qd - F sgn(qd): a joint with the servo's reflected gear friction, as the
    world applies it (semi-implicit Euler with stiction). `locked` joints never move."""

    def __init__(self, n=1, inertia=None, q0=0.0, locked=False):
        self.J = SERVO.reflected_inertia + 2.5e-4 if inertia is None else inertia
        self.B = SERVO.reflected_damping
        self.F = SERVO.reflected_friction
        self.q = np.full(n, q0, dtype=float)
        self.qd = np.zeros(n)
        self.locked = locked

    def step(self, tau, external=0.0):
        if self.locked:
            return
        drive = tau + external - self.B * self.qd
        stuck = (np.abs(self.qd) < 1e-9) & (np.abs(drive) <= self.F)
        qd = self.qd + DT * (drive - self.F * np.sign(np.where(self.qd != 0, self.qd, drive))) / self.J
        # Friction cannot reverse the motion within a step.
        qd = np.where(np.sign(qd) * np.sign(self.qd) < 0, 0.0, qd)
        self.qd = np.where(stuck, 0.0, qd)
        self.q = self.q + DT * self.qd


def simulate(model: ServoModel, plant: Plant, seconds: float, external=0.0, record=False):
    out = np.zeros(model.n)
    trace = []
    for _ in range(int(round(seconds / 0.01))):
        model.latch()
        for _ in range(10):
            model.tick(plant.q, plant.qd, out)
            plant.step(out, external)
            if record:
                trace.append((plant.q.copy(), out.copy()))
        model.settle(0.01, plant.q, plant.qd)
    return trace


def servo(n=1, **kw) -> ServoModel:
    model = ServoModel(SERVO, n, **kw)
    model.torque_enable[:] = 1
    model.latch()
    return model


def goal_ticks(angle):
    return int(round(512 + angle / RAD_PER_TICK))


# --- unit conversion (hal.ax12) --------------------------------------------------------


@given(st.lists(st.floats(-1.5, 1.5), min_size=18, max_size=18))
def test_joint_ticks_round_trip_through_the_joint_map(q):
    jm = JointMap.from_robot(ROBOT)
    q = np.array(q)
    ticks = jm.to_ticks(q)
    assert ticks.dtype == np.int64 and ticks.min() >= 0 and ticks.max() <= 1023
    assert np.all(np.abs(jm.to_joint(ticks) - q) <= RAD_PER_TICK / 2 + 1e-12)
    assert np.array_equal(jm.to_ticks(jm.to_joint(ticks)), ticks)


def test_position_conversion_centre_sign_offset_and_clipping():
    assert RAD_PER_TICK == pytest.approx(math.radians(300) / 1023)
    assert ax12.joint_to_ticks(0.0, 1, 0.0) == 512
    assert ax12.joint_to_ticks(0.1, -1, 0.0) == 512 - round(0.1 / RAD_PER_TICK)
    assert ax12.joint_to_ticks(0.0, 1, 0.1) == 512 + round(0.1 / RAD_PER_TICK)
    assert ax12.joint_to_ticks(9.0, 1, 0.0) == 1023 and ax12.joint_to_ticks(-9.0, 1, 0.0) == 0
    assert ax12.ticks_to_joint(512 + 100, -1, 0.05) == pytest.approx(-100 * RAD_PER_TICK - 0.05)


def test_direction_bit_of_speed_and_load():
    assert ax12.speed_to_ticks(1.0) == round(1.0 / ax12.SPEED_UNIT)
    assert ax12.speed_to_ticks(-1.0) == 1024 + round(1.0 / ax12.SPEED_UNIT)
    assert ax12.ticks_to_speed(1024 + 86) == pytest.approx(-86 * 0.111 * 2 * math.pi / 60)
    assert list(ax12.load_to_ticks(np.array([0.5, -0.5, 0.0]))) == [512, 1024 + 512, 0]
    assert ax12.ticks_to_load(1024 + 1023) == -1.0
    assert ax12.moving_speed_to_rad_s(0) == math.inf
    assert ax12.rad_s_to_moving_speed(ax12.moving_speed_to_rad_s(300)) == 300
    assert ax12.voltage_to_ticks(11.1) == 111 and ax12.ticks_to_voltage(111) == pytest.approx(11.1)


def test_joint_map_is_in_the_canonical_order():
    jm = JointMap.from_robot(ROBOT)
    assert jm.size == 18 and JointMap.index("RF", "tibia") == 11
    assert JointMap.names()[:4] == ("LF.coxa", "LF.femur", "LF.tibia", "LM.coxa")
    for i, name in enumerate(LEG_NAMES):
        leg = ROBOT.leg(name)
        assert list(jm.ids[3 * i:3 * i + 3]) == [j.servo_id for j in leg.joints]
        assert list(jm.sign[3 * i:3 * i + 3]) == [j.sign for j in leg.joints]


# --- firmware curve ----------------------------------------------------------------------


def test_slope_register_is_quantised_to_the_seven_ax12a_steps():
    raw = np.arange(0, 255)
    expected = np.select(
        [raw < 4, raw < 8, raw < 16, raw < 32, raw < 64, raw < 128], [2, 4, 8, 16, 32, 64], 128
    )
    assert np.array_equal(quantize_slope(raw), expected)


def test_compliance_curve_dead_band_punch_ramp_and_cap():
    e = np.arange(-60, 61)
    d = compliance_duty(e, 1, 1, 32, 32, 32, 1023)
    assert np.all(d[np.abs(e) <= 1] == 0)  # dead band 2M+1 ticks wide
    assert d[e == 2][0] == pytest.approx(32 / 1023 + (1 - 32 / 1023) / 32)  # punch + first ramp step
    assert np.all(d[e >= 33] == 1.0) and np.all(d[e <= -33] == -1.0)
    assert np.all(np.diff(d[e >= 2]) >= 0)
    assert np.allclose(d, -d[::-1])
    capped = compliance_duty(e, 1, 1, 32, 32, 32, 300)
    assert np.max(np.abs(capped)) == pytest.approx(300 / 1023)
    tiny = compliance_duty(e, 1, 1, 32, 32, 32, 10)  # torque limit below the punch caps the punch
    assert np.max(np.abs(tiny)) == pytest.approx(10 / 1023)


def test_compliance_margins_and_slopes_per_direction():
    e = np.arange(-40, 41)
    d = compliance_duty(e, 1, 6, 8, 128, 32, 1023)
    # Positive error (present clockwise of the goal): CW margin 1, slope 8.
    assert d[e == 2][0] > 0 and d[e == 9][0] == 1.0
    # Negative error: CCW margin 6, slope 128.
    assert np.all(d[(e < 0) & (e >= -6)] == 0) and -1.0 < d[e == -40][0] < -0.2


# --- motor line --------------------------------------------------------------------------


def test_motor_constants_reproduce_the_datasheet_points():
    m = MotorConstants.from_servo(SERVO)
    assert m.drive_gain * 12.0 == pytest.approx(SERVO.stall_torque)
    w0 = SERVO.no_load_speed
    # At the no-load speed the motor torque just covers the gear friction the plant applies.
    assert m.drive_gain * (12.0 - m.back_emf * w0) == pytest.approx(SERVO.reflected_damping * w0 + SERVO.reflected_friction)
    assert m.resistance == pytest.approx(SERVO.torque_constant * SERVO.gear_ratio / m.drive_gain)


@pytest.mark.parametrize("volts", [12.0, 9.0])
def test_free_running_speed_follows_the_no_load_speed_and_scales_with_voltage(volts):
    model = servo()
    model.voltage[:] = volts
    model.goal[:] = 1023
    plant = Plant(q0=-1.0)
    simulate(model, plant, 0.2)  # ~5 time constants of the loaded rotor (J / B: 42 ms)
    w = float(plant.qd[0])
    m = MotorConstants.from_servo(SERVO)
    expected = (m.drive_gain * volts - SERVO.reflected_friction) / (m.brake_damping + SERVO.reflected_damping)
    assert w == pytest.approx(expected, rel=0.03)
    if volts == 12.0:
        assert w == pytest.approx(SERVO.no_load_speed, rel=0.03)


def test_torque_off_gives_zero_torque_and_dead_band_brakes():
    model = servo()
    out = np.zeros(1)
    model.goal[:] = 512
    model.tick(np.zeros(1), np.array([2.0]), out)  # at the goal: dead band, shaft moving
    m = model.motor
    assert out[0] == pytest.approx(-m.brake_damping * 2.0)
    model.torque_enable[:] = 0
    model.latch()
    model.goal[:] = 900
    model.latch()
    model.tick(np.zeros(1), np.array([2.0]), out)
    assert out[0] == 0.0


def test_stall_torque_scales_with_torque_limit_and_voltage():
    out = np.zeros(1)
    model = servo()
    model.goal[:] = 800
    model.latch()
    model.tick(np.zeros(1), np.zeros(1), out)
    full = out[0]
    assert full == pytest.approx(SERVO.stall_torque * SERVO.supply_voltage / 12.0)
    model.torque_limit[:] = 512
    model.latch()
    model.tick(np.zeros(1), np.zeros(1), out)
    assert out[0] == pytest.approx(full * 512 / 1023)


def test_sensing_is_ten_bit_quantised_through_the_mount_and_encoder_offset():
    model = servo(3, sign=[1, -1, 1], offset=[0.0, 0.0, 0.1])
    q = np.array([0.0123, 0.0123, -0.2])
    ticks = model.sense(q)
    assert list(ticks) == [round(512 + 0.0123 / RAD_PER_TICK), round(512 - 0.0123 / RAD_PER_TICK), round(512 + (-0.1) / RAD_PER_TICK)]
    model.encoder_offset[:] = 0.05
    model.latch()
    assert model.sense(q)[0] == round(512 + (0.0123 + 0.05) / RAD_PER_TICK)


def test_sign_maps_torque_into_the_joint_frame():
    model = servo(2, sign=[1, -1])
    out = np.zeros(2)
    model.goal[:] = model.sense(np.zeros(2)) + np.array([100, -100])  # both goals at q = +0.51 rad
    model.latch()
    model.tick(np.zeros(2), np.zeros(2), out)
    assert out[0] > 0 and out[1] > 0


# --- dynamics with a plant ---------------------------------------------------------------


def test_step_response_has_a_plausible_time_constant_and_settles_in_the_dead_band():
    model = servo()
    plant = Plant()
    model.goal[:] = goal_ticks(0.5)
    trace = simulate(model, plant, 0.5, record=True)
    q = np.array([t[0][0] for t in trace])
    t63 = (np.argmax(q >= 0.63 * 0.5) + 1) * DT
    assert 0.03 < t63 < 0.2
    assert abs(model.goal[0] - model.present_position[0]) <= model.cw_margin[0] + 1


def test_load_and_speed_readouts_have_the_drive_direction():
    model = servo()
    plant = Plant()
    model.goal[:] = goal_ticks(0.8)
    simulate(model, plant, 0.05)
    assert model.present_speed[0] > 1.0
    assert 0.5 < model.present_load[0] <= 1.0


def test_speed_regulator_tracks_moving_speed():
    model = servo()
    model.moving_speed[:] = 200  # 200 * 0.111 rpm = 2.32 rad/s
    model.goal[:] = 1000
    plant = Plant(q0=-1.2)
    simulate(model, plant, 0.3)
    assert model.present_speed[0] == pytest.approx(200 * 0.111 * 2 * math.pi / 60, rel=0.1)


def test_gain_and_torque_cap_modifiers():
    out = np.zeros(3)
    model = servo(3)
    model.goal[:] = 800
    model.torque_gain[:] = [1.0, 0.5, 1.0]
    model.torque_cap[:] = [np.inf, np.inf, 0.2]
    model.latch()
    model.tick(np.zeros(3), np.zeros(3), out)
    assert out[1] == pytest.approx(out[0] * 0.5)
    assert out[2] == pytest.approx(0.2)


def test_goal_delay_shifts_the_response_by_whole_ticks():
    out = np.zeros(2)
    model = servo(2)
    model.goal_delay[:] = [0, 25]
    model.latch()
    model.reset_delay_line()
    model.goal[:] = 700
    model.latch()
    seen = []
    for _ in range(40):
        model.tick(np.zeros(2), np.zeros(2), out)
        seen.append(out.copy())
    seen = np.array(seen)
    assert seen[0, 0] > 0 and np.argmax(seen[:, 1] > 0) == 25


# --- alarms ------------------------------------------------------------------------------


def test_overload_sets_the_bit_and_shuts_down_after_a_second_of_saturated_stall():
    model = servo()
    plant = Plant(locked=True)
    model.goal[:] = 800
    simulate(model, plant, 0.9)
    assert model.error[0] & ERR_OVERLOAD == 0 and model.torque_limit[0] == 1023
    simulate(model, plant, 0.3)
    assert model.error[0] & ERR_OVERLOAD and model.torque_limit[0] == 0
    simulate(model, plant, 0.2)
    assert model.torque[0] == 0.0 and model.error[0] & ERR_OVERLOAD  # latched while shut down
    # The host revives it; with the stall gone the alarm clears and stays clear.
    model.goal[:] = model.present_position
    model.torque_limit[:] = 1023
    simulate(model, plant, 0.2)
    assert model.error[0] & ERR_OVERLOAD == 0 and model.torque_limit[0] == 1023


def test_overload_outside_the_shutdown_mask_only_reports():
    model = servo()
    model.alarm_shutdown[:] = 0
    model.goal[:] = 800
    simulate(model, Plant(locked=True), 1.3)
    assert model.error[0] & ERR_OVERLOAD and model.torque_limit[0] == 1023


def test_overheat_reaches_the_shutdown_in_a_forced_stall():
    model = servo()
    model.alarm_shutdown[:] = ERR_OVERHEAT  # let it cook: no overload shutdown
    model.goal[:] = 800
    plant = Plant(locked=True)
    t = 0.0
    while model.torque_limit[0] and t < 200:
        simulate(model, plant, 0.05)
        t += 0.05
    assert 30 < t < 150  # ~80 s for a full stall at 11.1 V (module docstring)
    assert model.temperature[0] > 70 and model.error[0] & ERR_OVERHEAT and model.torque_limit[0] == 0
    simulate(model, plant, 10.0)
    assert model.temperature[0] < 70.5  # no more heating after the shutdown
    assert model.current[0] == 0.0


def test_power_up_restores_ram_defaults():
    model = servo()
    model.torque_limit[:] = 0
    model.error[:] = ERR_OVERLOAD
    model.temperature[:] = 60
    model.power_up()
    assert model.torque_enable[0] == 0 and model.torque_limit[0] == SERVO.torque_limit
    assert model.error[0] == 0 and model.temperature[0] == AMBIENT


def test_voltage_outside_the_limits_sets_the_voltage_bit_only():
    model = servo()
    model.voltage[:] = 5.0
    simulate(model, Plant(), 0.1)
    assert model.error[0] & ERR_VOLTAGE and model.torque_limit[0] == 1023


def test_registers_are_views_that_accept_assignment():
    model = servo(4)
    model.torque_limit = 300  # assigning writes into the control table, it does not rebind
    model.torque_limit[1] = 200
    assert list(model.torque_limit) == [300, 200, 300, 300]
    model.goal[:] = 900
    model.latch()
    out = np.zeros(4)
    model.tick(np.zeros(4), np.zeros(4), out)
    assert out[1] == pytest.approx(out[0] * 200 / 300)


def test_drive_motor_line_and_account_are_tick_split_in_two():
    """A plant that applies the motor line itself (the world) gets tick()'s torques, heat and
    readouts to the last bit."""
    ticked, split = servo(3), servo(3)
    for model in (ticked, split):
        model.torque_cap[:] = [np.inf, 0.4, np.inf]
        model.moving_speed[:] = [0, 0, 100]
        model.goal[:] = [goal_ticks(0.8), goal_ticks(-0.5), goal_ticks(0.3)]
    plants = Plant(3), Plant(3)
    tau = np.zeros(3)
    u = np.zeros(3)
    heated = np.zeros(3)
    for _ in range(150):
        ticked.latch()
        split.latch()
        gain, damping, cap, _ = split.motor_line()
        applied = []
        for _ in range(10):
            ticked.tick(plants[0].q, plants[0].qd, tau)
            plants[0].step(tau)
            split.drive(plants[1].q, plants[1].qd, u)
            line = np.clip(gain * u - damping * plants[1].qd, -cap, cap)
            assert np.array_equal(line, tau)
            plants[1].step(line)
            applied.append(line)
        split.account(np.array(applied))
        ticked.settle(0.01, plants[0].q, plants[0].qd)
        split.settle(0.01, plants[1].q, plants[1].qd)
        assert np.array_equal(ticked.current, split.current)
        heated = np.maximum(heated, split.current)
    for name in ("current", "temperature", "present_load", "present_speed", "present_position", "torque"):
        assert np.array_equal(getattr(ticked, name), getattr(split, name)), name
    assert heated.min() > 0  # every servo drew current at some point
