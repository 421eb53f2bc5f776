"""The oe decision counts a residual only the way the ground can move the joint (oe.FootLever):
a leg held *below* a rising model (a rubber band at the apex) is not a contact, a leg held above
a descending one is. Before, the residual was signed along the model's velocity and both read
as blocked (rubber(t): 80.7 premature stops per 100 swings in the contact benchmark)."""
import numpy as np
import pytest

from estimator.freerun import GravityShape
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.oe_decision import Calibration, FootLever, directional, upward_push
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
        expected = np.maximum(directional(np.asarray(e.error), LEVER.directions(e.expected)), 0.0)
        assert np.allclose(est._legs[0].cusum[:3], expected, atol=1e-12)


def foot_sagittal(q):
    """(rho, z) of the foot in the leg frame (DESIGN 4), from the robot's link lengths."""
    a_c, a_f, a_t = ROBOT.coxa.length, ROBOT.femur.length, ROBOT.tibia.length
    return np.array([a_c + a_f * np.cos(q[1]) + a_t * np.sin(q[1] + q[2]),
                     a_f * np.sin(q[1]) - a_t * np.cos(q[1] + q[2])])


def foot_jacobian(q) -> np.ndarray:
    """d(rho, z) / d(theta_f, theta_t) at q, by central differences of `foot_sagittal`."""
    q = np.asarray(q, dtype=float)
    return np.column_stack([(foot_sagittal(q + dq) - foot_sagittal(q - dq)) / 2e-6
                            for dq in (np.array([0, 1e-6, 0]), np.array([0, 0, 1e-6]))])


def test_the_upward_push_is_the_vertical_foot_force_that_the_deflections_imply():
    """Equally stiff joints deflect by J^T F under a foot force F = (F_rho, F_z): upward_push gives
    a_f F_z back, whatever the horizontal part (a bump's face pushing the foot inward or out)."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        q = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 1.2), rng.uniform(-1.3, 0.6)])
        jac = foot_jacobian(q)
        force = rng.uniform([-1.0, 0.0], [1.0, 1.0]) * 0.05  # rad of deflection per m of lever
        deflection = jac.T @ force  # measured - expected on femur, tibia
        r = np.array([rng.normal(0, 0.01), -deflection[0], -deflection[1]])  # the coxa plays no part
        got = upward_push(r.tolist(), q.tolist(), LEVER.femur, LEVER.tibia)
        assert got == pytest.approx(LEVER.femur * force[1], abs=1e-7)
    # femur and tibia in line: no vertical force can be told from a push along the leg
    assert upward_push([0.0, -0.01, -0.01], [0.0, 0.3, 1.45], LEVER.femur, LEVER.tibia) == 0.0


def test_an_inward_push_turns_the_tibia_against_its_vertical_lever_but_counts_as_a_push_up():
    """A bump's edge: the ground pushes the foot up and inward. The tibia turns inward, the way a
    vertical push would not turn it, so the per-joint rule ignores it; the push weighs both joints."""
    q = np.array([0.0, 0.5, -0.3])  # foot outboard of the knee: a vertical push turns the tibia up
    deflection = foot_jacobian(q).T @ np.array([-0.08, 0.04])  # twice as much inward as up
    r = np.array([0.0, -deflection[0], -deflection[1]])
    d = directional(r, LEVER.directions(q))
    assert d[2] < 0  # the tibia's residual is against its vertical lever
    assert upward_push(r.tolist(), q.tolist(), LEVER.femur, LEVER.tibia) == pytest.approx(0.04 * LEVER.femur)
