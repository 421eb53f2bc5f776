"""The dataset-collection behaviour: pure paths and goals, no world."""
import math

import numpy as np
import pytest

from gait.collection import (
    DENSITY_RANGE, FootPathBehaviour, Interpolation, NO_RESTS, OperationalSpace, Rests, circle_path, circle_start,
    random_target_path, random_targets_behaviour, trial_behaviour, triangle_path, triangle_waypoints,
)
from gait.kinematics import robot_kinematics
from gait.robot import load_robot
from hal.emulator.world import standing_pose

ROBOT = load_robot()
KIN = robot_kinematics(ROBOT)
HOLD = standing_pose(ROBOT)


@pytest.mark.parametrize("text, kind, value", [
    ("0.4mm", "step", 0.0004), ("2 mm", "step", 0.002), ("0.1cm", "step", 0.001),
    ("3/cm", "density", 3.0), ("5ppcm", "density", 5.0), ("random", "random", 0.0),
])
def test_interpolation_parses_steps_densities_and_random(text, kind, value):
    i = Interpolation.parse(text)
    assert i.kind == kind and i.value == pytest.approx(value)


@pytest.mark.parametrize("text", ["fast", "0mm", "10cm", "0/cm", "500/cm", ""])
def test_interpolation_rejects_nonsense(text):
    with pytest.raises(ValueError):
        Interpolation.parse(text)


def test_random_target_path_keeps_the_step_rests_and_stays_reachable():
    rng = np.random.default_rng(3)
    start = KIN[0].fk(HOLD[0:3])
    path = random_target_path(KIN[0], start, 25, Interpolation.parse("0.4mm"), rng)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= 0.0004 + 1e-12
    still = steps < 1e-12
    assert still[: Rests().ticks[1] - 1].all()  # settles at the start
    assert still[Rests().ticks[1]:].sum() >= Rests().ticks[0]  # and rests at some targets
    assert all(KIN[0].reachable(p) for p in path[::50])


def test_random_target_path_is_deterministic_and_density_counts_points():
    start = KIN[0].fk(HOLD[0:3])
    a = random_target_path(KIN[0], start, 5, Interpolation.parse("3/cm"), np.random.default_rng(1), rests=NO_RESTS)
    b = random_target_path(KIN[0], start, 5, Interpolation.parse("3/cm"), np.random.default_rng(1), rests=NO_RESTS)
    assert np.array_equal(a, b)
    steps = np.linalg.norm(np.diff(a, axis=0), axis=1)
    assert np.median(steps) == pytest.approx(1 / 300, rel=0.2)  # 3 points per cm
    r = random_target_path(KIN[0], start, 30, Interpolation.parse("random"), np.random.default_rng(2), rests=NO_RESTS)
    moving = np.linalg.norm(np.diff(r, axis=0), axis=1)
    moving = moving[moving > 0]
    assert 0.01 / DENSITY_RANGE[1] * 0.5 < moving.min() and moving.max() < 0.01 / DENSITY_RANGE[0] * 1.5


def test_rests_draw_the_same_random_stream_whatever_the_probability():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    Rests(0.0).draw(a)
    Rests(1.0).draw(b)
    assert a.random() == b.random()
    with pytest.raises(ValueError):
        Rests(1.5)


def test_operational_space_samples_reachable_targets_in_its_box():
    space = OperationalSpace()
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = space.sample(KIN[0], rng)
        rho = math.hypot(p[0], p[1])
        assert space.reach[0] <= rho <= space.reach[1] and space.height[0] <= p[2] <= space.height[1]
        assert KIN[0].reachable(p)


def test_circle_is_ten_cm_in_a_hundred_ticks_from_the_top_descending_on_plus_y():
    c = (0.15, 0.0, -0.10)
    path = circle_path(c, 0.10, 100)
    assert path.shape == (100, 3)
    assert np.allclose(np.linalg.norm(path[:, 1:] - np.array(c[1:]), axis=1), 0.05)
    assert np.allclose(path[-1], circle_start(c, 0.10))  # closes on its start, the top
    assert path[0, 1] > 0 and path[0, 2] < circle_start(c)[2]  # first step: +y and down
    assert path[:, 2].argmin() == 49  # the lowest point half way


def test_deployment_triangle_is_equilateral_with_its_apex_above():
    w = triangle_waypoints((0.15, 0.0, -0.09), (1.0, 1.0), 0.05)
    sides = np.linalg.norm(np.diff(w, axis=0), axis=1)
    assert np.allclose(sides, 0.05 * math.sqrt(3))
    assert np.allclose(w[0], w[-1]) and w[0, 2] == pytest.approx(-0.09 + 0.075)
    path = triangle_path((0.15, 0.0, -0.09), (1.0, 0.0), 2, ROBOT.gait.swing_step, ROBOT.gait.swing_ramp)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= ROBOT.gait.swing_step + 1e-9


def test_behaviour_moves_one_leg_and_holds_the_others():
    beh = random_targets_behaviour(ROBOT, "RM", 4, Interpolation.parse("2mm"), HOLD, seed=1)
    assert beh.leg == 4 and len(beh) > 10
    first = beh.step(np.zeros(18))
    assert first.shape == (18,)
    others = np.r_[0:12, 15:18]
    for _ in range(len(beh) - 1):
        q = beh.step(None)
        assert np.array_equal(q[others], HOLD[others])
    assert beh.done
    assert np.array_equal(beh.step(), q)  # past the end it holds the last goal


def test_trial_behaviour_records_from_the_start_of_the_trial():
    start = circle_start((0.15, 0.0, -0.10))
    trial = circle_path((0.15, 0.0, -0.10))
    beh = trial_behaviour(ROBOT, "LF", start, trial, HOLD, lead=10, tail=10, settle=30)
    assert len(beh) - beh.record_from == 120
    assert np.allclose(KIN[0].fk(beh.leg_goals[beh.record_from]), start, atol=1e-9)
    direct = trial_behaviour(ROBOT, "LF", start, trial, HOLD, from_hold=False, settle=30)
    assert direct.record_from == 31  # no approach: the leg starts at the trial's start


def test_behaviour_rejects_bad_input():
    with pytest.raises(ValueError):
        FootPathBehaviour(ROBOT, "XX", np.zeros((3, 3)), HOLD)
    with pytest.raises(ValueError):
        FootPathBehaviour(ROBOT, "LF", np.zeros((3, 2)), HOLD)
    with pytest.raises(ValueError):
        random_target_path(KIN[0], np.zeros(3), 0, Interpolation.parse("1mm"), np.random.default_rng())
