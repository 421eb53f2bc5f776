"""The oe decision counts a residual only the way the ground can move the joint (oe.FootLever):
a leg held *below* a rising model (a rubber band at the apex) is not a contact, a leg held above
a descending one is. Before, the residual was signed along the model's velocity and both read
as blocked (rubber(t): 80.7 premature stops per 100 swings in the contact benchmark)."""
import numpy as np
import pytest

from estimator.freerun import GravityShape
from estimator.oe import Calibration, FootLever, FreeRunEstimator, FreeRunModel, directional
from gait.robot import load_robot

ROBOT = load_robot()
GRAV = GravityShape.from_robot(ROBOT)
PARAMS = np.array([
    [0.75, -0.02, 0.08, 0.0, -0.0004, 0.0, 0.0],
    [0.74, -0.03, 0.10, 0.007, -0.0009, 0.0, 0.0],
    [0.74, -0.03, 0.10, 0.013, -0.0009, 0.0, 0.0],
])
CAL = Calibration(np.full(3, 0.002), np.full(3, 0.01), np.full(3, 0.015), np.array([False, True, True]))
Q0 = np.array([0.0, 0.5, -0.3])  # femur lever 0.42 of its longest: counted in full
LEVER = FootLever.from_robot(ROBOT)


def first_contact(goal_offset, ticks=40):
    """The leg stays at Q0 while the goal sits `goal_offset` away: the tick of the first contact."""
    est = FreeRunEstimator(FreeRunModel(PARAMS, GRAV, CAL), adapt=False)
    est.start_swing(0, Q0, Q0)
    goal = Q0 + goal_offset
    for k in range(ticks):
        if est.update(0, goal, Q0, checking=True).contact:
            return k
    return None


def test_a_femur_held_below_a_rising_model_is_not_a_contact():
    assert first_contact(np.array([0.0, 0.05, 0.0])) is None


def test_a_femur_held_above_a_descending_model_is_a_contact_within_a_few_ticks():
    k = first_contact(np.array([0.0, -0.05, 0.0]))
    assert k is not None and k <= 5, k


@pytest.mark.parametrize("q, femur, tibia", [
    ((0.0, 0.5, -0.3), 1.0, 0.66),  # foot outboard of the knee: a push turns both up
    ((0.0, 1.2, -1.6), -0.46, -1.0),  # foot inboard of the knee, femur steep: both levers reversed
    ((0.0, 0.3, -0.3), 1.0, 0.0),  # foot right below the knee: the tibia cannot feel a push
])
def test_the_lever_directions_follow_the_foot_geometry(q, femur, tibia):
    d = LEVER.directions(np.array(q))
    assert d[0] == 0.0
    assert d[1] == pytest.approx(femur, abs=0.01) and d[2] == pytest.approx(tibia, abs=0.01)
    r = np.array([0.01, -0.01, -0.01])  # measured above the model on femur and tibia
    assert directional(r, d)[0] == 0.01  # the coxa counts unsigned
    assert directional(r, d)[1] == pytest.approx(0.01 * d[1]) and np.sign(directional(r, d)[1]) == np.sign(femur)


def test_the_per_tick_decision_counts_what_the_calibration_counts():
    """The hot path's floats and `directional` on `FootLever.directions` (the calibration's
    arrays) give the same directional residual, so the thresholds fit the statistic."""
    cal = Calibration(np.zeros(3), np.full(3, np.inf), np.full(3, np.inf), np.ones(3, dtype=bool))
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = Q0 + rng.uniform([-0.5, -0.8, -1.0], [0.5, 1.0, 1.0])
        est = FreeRunEstimator(FreeRunModel(PARAMS, GRAV, cal), adapt=False)
        est.start_swing(0, q, q)
        meas = q + rng.normal(0, 0.01, 3)
        e = est.update(0, q + rng.normal(0, 0.05, 3), meas, checking=True)
        expected = np.maximum(directional(e.error, LEVER.directions(e.expected)), 0.0)
        assert np.allclose(est._legs[0].cusum, expected, atol=1e-12)
