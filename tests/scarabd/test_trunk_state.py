"""The trunk's state from the legs (scarabd.trunk_state) and its watch (SafetyWatch.on_trunk):
pure logic. The bends a known set of foot forces would cause are built here from the leg's
forward kinematics (a finite-difference Jacobian, not the sensor's analytic one) and the AX-12
compliance curve, and the sensor must read the forces back."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gait.kinematics import ik_nearest_all, robot_kinematics
from gait.robot import load_robot
from hal.ax12 import RAD_PER_TICK
from scarabd.safety import SafetyConfig, SafetyWatch
from scarabd.trunk_state import ComplianceCurve, TrunkReading, TrunkSensor, TrunkState, classify

ROBOT = load_robot()
KIN = robot_kinematics(ROBOT)
WEIGHT = ROBOT.total_mass * 9.81
ALL_LEGS = [True] * 6
LIMITS = SafetyConfig().trunk_limits


def pose(reach: float, height: float) -> np.ndarray:
    return ik_nearest_all(KIN, np.array([k.leg_to_body((reach, 0.0, -height)) for k in KIN]))


STAND = pose(ROBOT.gait.stand_reach, ROBOT.gait.stand_height)


def jacobian(leg: int, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d foot (body frame) / d joints, by central differences of the forward kinematics."""
    cols = []
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        cols.append((KIN[leg].fk_body(q + dq) - KIN[leg].fk_body(q - dq)) / (2 * h))
    return np.array(cols).T


def bend_for(torque: float, curve: ComplianceCurve) -> float:
    """The bend (rad) at which the servo pushes back with `torque` (inverse compliance curve);
    a torque under the punch holds within the margin (friction in the servo does the rest)."""
    size = abs(torque)
    assert size < curve.limit, "pick forces the servo can hold"
    ticks = curve.margin + curve.slope * max(size - curve.punch, 0.0) / (curve.limit - curve.punch)
    return math.copysign(ticks * RAD_PER_TICK, torque)


def measured_under(forces: np.ndarray, goals: np.ndarray = STAND, fraction: float = 1.0) -> np.ndarray:
    """Joint angles of servos holding `goals` while each foot is pushed by forces[leg] (N, body frame)."""
    curve = ComplianceCurve.of(ROBOT, fraction)
    q = goals.copy()
    for leg in range(6):
        torques = jacobian(leg, goals[3 * leg : 3 * leg + 3]).T @ forces[leg]
        q[3 * leg : 3 * leg + 3] += [bend_for(t, curve) for t in torques]
    return q


def weight_on_feet(tilt: float, share: float = 1.0) -> np.ndarray:
    """Each foot carries 1/6 of `share` of the robot's weight, "up" tilted by `tilt` about body x."""
    up = np.array([0.0, -math.sin(tilt), math.cos(tilt)])
    return np.tile(share * WEIGHT / 6 * up, (6, 1))


# --- the compliance curve ---------------------------------------------------------------------------


def test_the_compliance_curve_is_the_ax12s_margin_punch_and_slope():
    c = ComplianceCurve.of(ROBOT)
    s = ROBOT.servo
    stall = s.stall_torque * s.supply_voltage / 12.0
    assert c.torque(0.9 * RAD_PER_TICK) == 0.0  # inside the 1-tick margin
    assert c.torque(-2 * RAD_PER_TICK) == pytest.approx(-(c.punch + (c.limit - c.punch) / 32))
    assert c.torque(100 * RAD_PER_TICK) == pytest.approx(stall)  # past the slope: the Torque Limit
    assert ComplianceCurve.of(ROBOT, 0.5).limit == pytest.approx(stall / 2)


# --- the sensor: forces at the feet back from the bends -----------------------------------------------


@pytest.mark.parametrize("tilt", [0.0, 0.3, 0.6])
def test_the_legs_read_the_weight_they_carry_and_which_way_is_up(tilt):
    r = TrunkSensor(ROBOT).read(measured_under(weight_on_feet(tilt)), STAND, ALL_LEGS)
    assert r.load == pytest.approx(1.0, abs=0.03)
    assert r.support == pytest.approx(math.cos(tilt), abs=0.03)
    assert r.tilt == pytest.approx(tilt, abs=0.03)
    assert r.legs == 6
    assert classify(r, LIMITS) is (TrunkState.TILTED if tilt > LIMITS.tilt_rad else TrunkState.UPRIGHT)


def test_a_steeper_tilt_than_the_limit_reads_tilted():
    r = TrunkSensor(ROBOT).read(measured_under(weight_on_feet(0.75)), STAND, ALL_LEGS)
    assert classify(r, LIMITS) is TrunkState.TILTED


def test_legs_pressed_towards_the_back_read_flipped_and_hanging_legs_unloaded():
    sensor = TrunkSensor(ROBOT)
    on_its_back = sensor.read(measured_under(weight_on_feet(0.0, share=-0.8)), STAND, ALL_LEGS)
    assert on_its_back.support == pytest.approx(-0.8, abs=0.03)
    assert classify(on_its_back, LIMITS) is TrunkState.FLIPPED
    hanging = sensor.read(measured_under(weight_on_feet(0.0, share=-0.25)), STAND, ALL_LEGS)
    assert classify(hanging, LIMITS) is TrunkState.UNLOADED
    assert classify(sensor.read(STAND, STAND, ALL_LEGS), LIMITS) is TrunkState.UNLOADED  # no bend, no load


def hanging_but(pulled: dict[int, float]) -> np.ndarray:
    """Hanging legs (each pulled toward the back by about its own weight, 0.05 of the robot's),
    but for the legs in `pulled`: pressed toward the back by that share of the robot's weight."""
    forces = np.zeros((6, 3))
    forces[:, 2] = -0.05 * WEIGHT
    for leg, share in pulled.items():
        forces[leg, 2] = -share * WEIGHT
    return forces


@pytest.mark.parametrize("pulled", [{0: 0.3}, {0: 0.6}, {0: 0.3, 3: 0.3}], ids=["one band", "a strong band", "two bands"])
def test_one_or_two_legs_pulled_toward_the_back_are_not_the_ground_of_a_robot_on_its_back(pulled):
    """A rubber band on a hanging femur pulls it down as the ground pressing that knee would
    (the lifted robot's support goes past flipped_support); a robot on its back lies on at
    least three knees, so with the others hanging it reads unloaded, not flipped."""
    r = TrunkSensor(ROBOT).read(measured_under(hanging_but(pulled)), STAND, ALL_LEGS)
    assert r.support <= LIMITS.flipped  # the old rule read this as flipped
    assert r.third_pressed == pytest.approx(-0.05, abs=0.01)  # the third most pressed leg hangs
    assert classify(r, LIMITS) is TrunkState.UNLOADED
    assert r.as_fields()["third_pressed"] == round(r.third_pressed, 3)


def test_the_same_push_on_three_knees_reads_flipped():
    r = TrunkSensor(ROBOT).read(measured_under(hanging_but({0: 0.2, 2: 0.2, 4: 0.2})), STAND, ALL_LEGS)
    assert r.support == pytest.approx(-0.75, abs=0.03) and r.third_pressed == pytest.approx(-0.2, abs=0.01)
    assert classify(r, LIMITS) is TrunkState.FLIPPED
    # fewer than three legs on the ground can never read flipped
    two = TrunkSensor(ROBOT).read(measured_under(hanging_but({0: 0.5, 2: 0.5})), STAND, [k in (0, 2) for k in range(6)])
    assert two.support <= LIMITS.flipped and two.third_pressed == math.inf
    assert classify(two, LIMITS) is TrunkState.UNLOADED and two.as_fields()["third_pressed"] is None


def test_feet_drawn_up_above_the_belly_read_on_its_belly():
    sensor = TrunkSensor(ROBOT)
    belly = -ROBOT.body_size[2] / 2
    standing = sensor.read(STAND, STAND, ALL_LEGS)
    assert standing.belly_clearance == pytest.approx(belly + ROBOT.gait.stand_height + ROBOT.foot_radius)
    drawn_up = pose(ROBOT.gait.sit_reach, -belly - ROBOT.foot_radius - 0.01)  # soles 1 cm above the belly
    r = sensor.read(drawn_up, drawn_up, ALL_LEGS)
    assert r.belly_clearance == pytest.approx(-0.01, abs=1e-6)
    assert classify(r, LIMITS) is TrunkState.ON_BELLY


def test_a_softer_servo_needs_a_bigger_bend_for_the_same_force_once_the_sensor_is_told():
    sensor = TrunkSensor(ROBOT)
    soft = measured_under(weight_on_feet(0.0), fraction=0.5)
    assert sensor.read(soft, STAND, ALL_LEGS).support > 1.5  # read at full torque: too heavy
    for j in range(18):
        sensor.set_torque_fraction(j, 0.5)
    assert sensor.read(soft, STAND, ALL_LEGS).support == pytest.approx(1.0, abs=0.03)


def test_only_the_legs_on_the_ground_are_summed():
    forces = weight_on_feet(0.0)
    forces[2] *= -2.0  # a swinging leg flung about: its bends are no load
    on_ground = [k != 2 for k in range(6)]
    r = TrunkSensor(ROBOT).read(measured_under(forces), STAND, on_ground)
    assert r.legs == 5 and r.support == pytest.approx(5 / 6, abs=0.03)


# --- the watch: how long a reading must last, and what it decides ------------------------------------

ON_ITS_FEET = TrunkReading(0.85, 0.85, 0.02, 0.074, 6)
HANGING = TrunkReading(-0.25, 0.25, math.pi, 0.08, 6)
ON_ITS_KNEES = TrunkReading(-0.6, 0.6, math.pi, 0.08, 6)


def tilted(angle: float) -> TrunkReading:
    return TrunkReading(0.8 * math.cos(angle), 0.8, angle, 0.074, 6)


def feed(watch: SafetyWatch, reading: TrunkReading, ticks: int) -> list[str]:
    return [a.kind for _ in range(ticks) for a in watch.on_trunk(reading)]


def test_a_flipped_reading_decides_after_flipped_s_and_single_dips_of_hanging_legs_do_not():
    w = SafetyWatch(SafetyConfig(flipped_s=0.1), period_s=0.01)
    for _ in range(20):
        assert feed(w, ON_ITS_KNEES, 1) + feed(w, HANGING, 5) == []  # one tick at a time is noise
    assert feed(w, ON_ITS_KNEES, 9) == []
    assert feed(w, ON_ITS_KNEES, 1) == ["flipped"]
    assert feed(w, ON_ITS_KNEES, 100) == []  # decided once
    assert w.flipped and w.snapshot()["trunk"] == "flipped"
    assert "upside down" in w.refusal("stand") and "0.60 of its weight" in w.refusal("stand")


def test_a_flipped_robot_is_righted_only_once_its_feet_carry_it_for_landed_s():
    w = SafetyWatch(SafetyConfig(flipped_s=0.1, landed_s=0.3), period_s=0.01)
    feed(w, ON_ITS_KNEES, 10)
    assert feed(w, ON_ITS_FEET, 20) + feed(w, HANGING, 1) == []  # a bump while being turned over
    assert feed(w, ON_ITS_FEET, 29) == []
    assert feed(w, ON_ITS_FEET, 1) == ["righted"]
    assert not w.flipped and w.refusal("stand") is None and w.snapshot()["trunk"] == "upright"


def test_a_tilt_past_the_limit_decides_after_tilted_s_even_hovering_at_the_limit():
    c = SafetyConfig(tilt_limit_rad=0.6, tilted_s=0.5)
    w = SafetyWatch(c, period_s=0.01)
    assert feed(w, tilted(0.5), 300) == []  # steep, but within the limit
    hovering = [tilted(0.62), tilted(0.57)] * 24  # dips back under the limit, not past its hysteresis
    assert [k for r in hovering for k in feed(w, r, 1)] == []
    assert feed(w, tilted(0.62), 2) == ["tilted"]  # 50 readings since it went past
    assert w.refusal("stand") is None and "0.62 rad, past the 0.6 rad limit" in w.refusal("walk")
    assert feed(w, ON_ITS_FEET, 30) == ["level"]
    assert w.refusal("walk") is None


def test_a_lifted_robot_lands_on_its_feet_not_on_a_bump_while_it_hangs():
    w = SafetyWatch(SafetyConfig(lifted_s=0.2, landed_s=0.3), period_s=0.01)
    for _ in range(20):
        w.on_stance(-0.04, 6)
    assert w.lifted and "carry no weight" in w.refusal("stand")
    assert feed(w, HANGING, 50) + feed(w, ON_ITS_FEET, 10) + feed(w, HANGING, 50) == []
    assert feed(w, ON_ITS_FEET, 30) == ["landed"]


def test_a_robot_lifted_then_set_down_on_its_back_is_flipped_and_never_lands():
    w = SafetyWatch(SafetyConfig(lifted_s=0.2, flipped_s=0.1), period_s=0.01)
    for _ in range(20):
        w.on_stance(-0.04, 6)
    assert feed(w, HANGING, 50) + feed(w, ON_ITS_KNEES, 10) == ["flipped"]
    assert not w.lifted and w.trunk == "flipped"
    assert all(w.on_stance(-0.04, 6) == () for _ in range(50))  # no "lifted" on top of flipped


def test_standing_up_again_from_sitting_forgets_the_trunk_torque_was_off():
    w = SafetyWatch(SafetyConfig(flipped_s=0.1), period_s=0.01)
    feed(w, ON_ITS_KNEES, 10)
    w.rearm()
    assert w.trunk == "upright" and w.refusal("stand") is None
    assert feed(w, ON_ITS_KNEES, 10) == ["flipped"]  # and judges it afresh


def test_the_trunk_thresholds_are_validated():
    with pytest.raises(ValueError, match="flipped_support < 0 < supported"):
        SafetyConfig(flipped_support=0.1).check()
    with pytest.raises(ValueError, match="tilt_limit_rad"):
        SafetyConfig(tilt_limit_rad=2.0).check()
    with pytest.raises(ValueError, match="flipped_torque"):
        SafetyConfig(flipped_torque=0.0).check()
