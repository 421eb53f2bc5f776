"""The analytic leg + servo model (seed eqs. 5-9): physics checks, identification, detection."""
import functools
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from estimator.dynamic import DATASHEET_VOLTAGE, DEFAULT_MARGIN, DynamicEstimator, DynamicModel, LegDynamics, firmware_slope, replace_servo
from lab.training.dynamic_fit import fit_dynamic
from lab.logio import JointLog
from lab.metrics import prediction_score
from estimator.registry import make_estimator
from gait.robot import JOINT_NAMES, load_robot
from hal.ax12 import RAD_PER_TICK

ROBOT = load_robot()
MODEL = DynamicModel.from_robot(ROBOT)


def _full_d(leg, q):
    dcc, dff, dft, dtt, *_ = leg.terms(tuple(q), (0.0, 0.0, 0.0))
    return np.array([[dcc, 0, 0], [0, dff, dft], [0, dft, dtt]])


def test_parameters_come_from_the_robot_description():
    s, leg = ROBOT.servo, MODEL.leg_dynamics
    assert (leg.a_c, leg.a_f, leg.a_t) == (ROBOT.coxa.length, ROBOT.femur.length, ROBOT.tibia.length)
    assert leg.mass == tuple(l.mass for l in ROBOT.links) and leg.com == tuple(l.com for l in ROBOT.links)
    p = MODEL.servo
    assert p.inertia == s.reflected_inertia and p.damping == s.reflected_damping and p.friction == s.reflected_friction
    assert p.volt_to_torque == pytest.approx(s.stall_torque / DATASHEET_VOLTAGE)  # stalls at the datasheet torque
    assert p.kp == pytest.approx(s.supply_voltage / (firmware_slope(s.compliance_slope) * RAD_PER_TICK))
    assert [firmware_slope(r) for r in (0, 3, 4, 31, 32, 63, 64, 254)] == [2, 2, 4, 16, 32, 32, 64, 128]


def test_gravity_and_mass_matrix():
    leg = MODEL.leg_dynamics
    (mc, mf, mt), (_, acf, act) = leg.mass, leg.com
    # femur horizontal, tibia hanging straight down: the femur holds both, the tibia nothing
    assert np.allclose(leg.inverse((0.3, 0.0, 0.0), np.zeros(3), np.zeros(3)), [0, 9.81 * (mf * acf + mt * leg.a_f), 0])
    # tibia horizontal outward: it holds its own weight at its centre of mass
    tau = leg.inverse((0.0, 0.0, math.pi / 2), np.zeros(3), np.zeros(3))
    assert tau[2] == pytest.approx(9.81 * mt * act)
    # femur tip up 0.5 rad with the tibia vertical: the femur's lever shrinks by cos 0.5
    tau = leg.inverse((0.0, 0.5, -0.5), np.zeros(3), np.zeros(3))
    assert np.allclose(tau, [0, 9.81 * math.cos(0.5) * (mf * acf + mt * leg.a_f), 0])
    for q in np.random.default_rng(0).uniform(-1.5, 1.5, (20, 3)):
        for rods in (False, True):
            assert np.linalg.eigvalsh(_full_d(LegDynamics.from_robot(ROBOT, rods=rods), q)).min() > 0


def _centres(leg, q):
    """CoM positions (3, 3) and link directions (3, 3) in the leg frame, written from scratch."""
    c, f, t = q
    e_r = np.array([math.cos(c), math.sin(c), 0.0])
    e_z = np.array([0.0, 0.0, 1.0])
    knee = leg.a_c * e_r + leg.a_f * (math.cos(f) * e_r + math.sin(f) * e_z)
    d_f = math.cos(f) * e_r + math.sin(f) * e_z
    d_t = math.sin(f + t) * e_r - math.cos(f + t) * e_z
    pts = [leg.com[0] * e_r, leg.a_c * e_r + leg.com[1] * d_f, knee + leg.com[2] * d_t]
    return np.array(pts), np.array([e_r, d_f, d_t])


def _lagrange_torque(leg, q, qd, qdd, h_in=1e-6, h_out=1e-4):
    """tau = d/dt dL/dqd - dL/dq by finite differences of an independent energy expression:
    KE = 1/2 sum m |p_dot|^2 (+ 1/2 I0 |d_dot|^2 for thin rods), PE = sum m g z."""
    lengths = (leg.a_c, leg.a_f, leg.a_t)

    def jac(qq):
        jp, jd = np.zeros((3, 3, 3)), np.zeros((3, 3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h_in
            (p1, d1), (p0, d0) = _centres(leg, qq + e), _centres(leg, qq - e)
            jp[:, :, k], jd[:, :, k] = (p1 - p0) / (2 * h_in), (d1 - d0) / (2 * h_in)
        return jp, jd

    def mass(qq):
        jp, jd = jac(qq)
        m = sum(leg.mass[i] * jp[i].T @ jp[i] for i in range(3))
        if leg.rods:
            m = m + sum(leg.mass[i] * lengths[i] ** 2 / 12 * jd[i].T @ jd[i] for i in range(3))
        return m

    def potential(qq):
        return leg.g * sum(leg.mass[i] * _centres(leg, qq)[0][i, 2] for i in range(3))

    m_dot = (mass(q + h_out * qd) - mass(q - h_out * qd)) / (2 * h_out)
    tau = mass(q) @ qdd + m_dot @ qd
    for k in range(3):
        e = np.zeros(3)
        e[k] = h_out
        dm = (mass(q + e) - mass(q - e)) / (2 * h_out)
        tau[k] -= 0.5 * qd @ dm @ qd
        tau[k] += (potential(q + e) - potential(q - e)) / (2 * h_out)
    return tau


@pytest.mark.parametrize("rods", [False, True])
def test_inverse_dynamics_matches_an_independent_lagrangian(rods):
    leg = LegDynamics.from_robot(ROBOT, rods=rods)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, qd, qdd = rng.uniform(-1.2, 1.2, 3), rng.uniform(-6, 6, 3), rng.uniform(-100, 100, 3)
        assert np.allclose(leg.inverse(q, qd, qdd), _lagrange_torque(leg, q, qd, qdd), rtol=1e-5, atol=1e-7)


def test_without_the_leg_it_is_the_known_linear_servo_system():
    """Massless links, no friction, no saturation: J q'' + B q' = k_v k_p (u - q) per joint,
    which the 1 kHz integration must follow against the exact (matrix exponential) solution."""
    servo = replace(MODEL.servo, friction=0.0)
    model = DynamicModel(LegDynamics(0.05, 0.07, 0.13, (0.02, 0.02, 0.05), (0.0, 0.0, 0.0)), servo)
    k, b, j = servo.volt_to_torque * servo.kp, servo.damping, servo.inertia
    a = np.array([[0.0, 1.0, 0.0], [-k / j, -b / j, k / j], [0.0, 0.0, 0.0]])  # state (q, qd, u)
    step = expm(a * 0.01)
    u = np.array([0.02, -0.03, 0.01])
    q, qd = np.zeros(3), np.zeros(3)
    exact = np.vstack([np.zeros(3), np.zeros(3), u])
    for _ in range(50):  # 0.5 s: the calibrated rotor rings a little longer than 0.4 s
        q, qd = model.step(q, qd, u)
        exact = step @ exact
        assert np.allclose(q, exact[0], atol=5e-4) and np.allclose(qd, exact[1], atol=0.02)
    assert np.allclose(q, u, atol=1e-4)  # settles on the goal


def _goals(rng, n_targets, speed=0.012):
    low, high = np.array([-0.6, -0.9, -0.2]), np.array([0.6, 0.5, 1.2])
    pts = rng.uniform(low, high, (n_targets, 3))
    runs = []
    for a, b in zip(pts[:-1], pts[1:]):
        runs.append(np.tile(a, (int(rng.integers(0, 3)) * 10, 1)))
        runs.append(np.linspace(a, b, int(np.ceil(np.abs(b - a).max() / speed)) + 1, endpoint=False))
    return np.concatenate(runs)


def _free_motion(model, u, quantise=True):
    """What a leg following the model reports: meas[k] is read at tick k, then u[k] is sent."""
    q, qd = u[0], np.zeros(3)
    meas = np.empty_like(u)
    for k in range(len(u)):
        meas[k] = q
        q, qd = model.step(q, qd, u[k])
    return np.round(meas / RAD_PER_TICK) * RAD_PER_TICK if quantise else meas


def _log(u, meas):
    return JointLog({"period": "0.01", "source": "dynamic model"}, np.arange(len(u)) * 0.01, None, JOINT_NAMES, u, meas)


TRUE = replace_servo(MODEL, kp=MODEL.servo.kp * 0.6)
U = _goals(np.random.default_rng(2), 25)


@functools.cache
def fitted():
    """The model fitted to TRUE's free motion, once, when a test first asks (not at collection)."""
    return fit_dynamic(_log(U, _free_motion(TRUE, U)), ROBOT, horizon=50)


def test_fit_recovers_the_servo_gain_and_sets_margins():
    assert fitted().servo.kp == pytest.approx(TRUE.servo.kp, rel=0.03)
    assert np.all(fitted().margins < 0.02) and np.all(fitted().margins > 0)
    score = prediction_score(fitted(), _log(U, _free_motion(TRUE, U)), "free_run", 50)
    assert max(score.rmse) < 0.003  # about the encoder's quantisation


def test_batch_paths_agree_with_the_scalar_step():
    u = _goals(np.random.default_rng(3), 4)
    meas = _free_motion(MODEL, u, quantise=False)
    one = MODEL.predict_segment(u, meas, "one_step")
    for k in (1, 2, 30, len(u) - 1):
        qd = (meas[k - 1] - meas[k - 2]) / 0.01 if k >= 2 else np.zeros(3)
        assert np.allclose(one[k], MODEL.step(meas[k - 1], qd, u[k - 1])[0], atol=1e-12)
    free = MODEL.predict_segment(u, meas, "free_run")
    chunks = MODEL.predict_segment(u, meas, "free_run", horizon=len(u))
    assert np.allclose(free[1:], meas[1:], atol=1e-12)  # the model reproduces its own motion
    assert np.allclose(chunks[1:], free[1:], atol=1e-12)


def test_save_load_round_trips_predictions(tmp_path):
    fitted().save(tmp_path / "dyn.model")
    back = DynamicModel.load(tmp_path / "dyn.model")
    assert back.servo == fitted().servo and back.leg_dynamics == fitted().leg_dynamics
    assert np.array_equal(back.margins, fitted().margins) and back.training == fitted().training
    meas = _free_motion(TRUE, U[:300])
    assert np.array_equal(back.predict_segment(U[:300], meas, "free_run", 40),
                          fitted().predict_segment(U[:300], meas, "free_run", 40), equal_nan=True)
    est = make_estimator(f"dynamic:{tmp_path / 'dyn.model'}", ROBOT)
    assert np.array_equal(est.estimators[3].margins, fitted().margins)


def _ramp(direction=(0.5, -0.6, 0.6), speed=0.02):
    rest = np.tile([0.0, -0.3, 0.5], (10, 1))
    return np.vstack([rest, rest[-1] + np.outer(np.arange(1, 41) * speed, direction)])


def _swing(estimator, u, meas, start=5):
    estimator.start_swing(2, meas[start], u[start])
    return [k for k in range(start + 1, len(u)) if estimator.update(2, u[k - 1], meas[k], True).contact]


@pytest.mark.parametrize("which, within", [("default", 5), ("fitted", 3)])
@pytest.mark.parametrize("joint", [0, 1, 2])
def test_a_blocked_joint_is_flagged_and_free_motion_is_not(which, within, joint):
    model = MODEL if which == "default" else fitted()
    est = DynamicEstimator(model)
    truth = MODEL if which == "default" else TRUE
    u = _ramp()
    meas = _free_motion(truth, u)
    assert _swing(est, u, meas) == []
    block = 30
    meas[block:, joint] = meas[block, joint]
    hits = _swing(est, u, meas)
    assert hits and block < hits[0] <= block + within, hits
    # the error persists: the model never re-reads the blocked joint during the swing
    assert hits == list(range(hits[0], len(u)))


def test_no_contact_on_long_free_motion_of_the_same_model():
    for model, truth in ((MODEL, MODEL), (fitted(), TRUE)):
        est = DynamicEstimator(model)
        u = _goals(np.random.default_rng(5), 8)
        assert _swing(est, u, _free_motion(truth, u), start=0) == []
    assert np.all(MODEL.margins == DEFAULT_MARGIN)


def test_terms_from_constants_made_once_are_the_terms():
    from estimator.dynamic import _ARRAY
    rng = np.random.default_rng(3)
    rows = 500
    for rods in (False, True):
        mass = tuple(m * rng.uniform(0.5, 1.5, rows) for m in MODEL.leg_dynamics.mass)
        leg = replace(MODEL.leg_dynamics, rods=rods, mass=mass)
        q = tuple(rng.uniform(-2, 2, (3, rows)))
        qd = tuple(rng.uniform(-9, 9, (3, rows)) * (rng.random((3, rows)) > 0.2))  # some exactly at rest
        for inertia in (None, tuple(rng.uniform(0, 1e-4, (3, rows)))):
            plain = leg.terms(q, qd, _ARRAY, inertia=inertia)
            once = leg.terms(q, qd, _ARRAY, constants=leg.constants(inertia))
            for a, b in zip(plain, once):
                np.testing.assert_array_equal(a, b)
    leg, q, qd = MODEL.leg_dynamics, (0.1, 0.4, -0.9), (1.0, -2.0, 3.0)
    assert leg.terms(q, qd) == leg.terms(q, qd, constants=leg.constants())
