"""The oe estimator's per-tick path: same numbers as the array reference, the shipped default
model, the timing hook, and `scarab train --kind oe` input errors."""
import math

import numpy as np
import pytest


from estimator import registry
from estimator.oe import NEVER, replace_calibration
from estimator.freerun import GravityShape, step
from estimator.oe import LIFT_OFF_TICKS, FreeRunEstimator, FreeRunModel, time_update
from estimator.oe_decision import Calibration
from gait.robot import load_robot

ROBOT = load_robot()
GRAV = GravityShape.from_robot(ROBOT)
PARAMS = np.array([
    [0.75, -0.02, 0.08, 0.0, -0.0004, 0.0, 0.0],
    [0.74, -0.03, 0.10, 0.007, -0.0009, 0.0001, -0.0003],
    [0.74, -0.03, 0.10, 0.013, -0.0009, -0.0001, 0.0],
])
PSI_RMS = np.full_like(PARAMS, 0.5)


def swing(seed):
    rng = np.random.default_rng(seed)
    t = np.arange(90)[:, None]
    goals = np.array([0.1, 0.3, -0.2]) + 0.2 * np.sin(0.04 * t + rng.uniform(0, 3, 3))
    meas = goals + rng.normal(0, 0.003, goals.shape)  # a leg the model does not match exactly
    return goals, meas


def test_the_fast_path_computes_what_the_array_step_computes_and_adaptation_changes_models_between_swings():
    model = FreeRunModel(PARAMS, GRAV, replace_calibration(FreeRunModel(PARAMS, GRAV, None), NEVER).calibration,
                         psi_rms=PSI_RMS)
    est = FreeRunEstimator(model, adapt=True)
    for seed in range(4):  # adaptation carries over from swing to swing
        goals, meas = swing(seed)
        params = est.params(2) if seed else PARAMS
        est.start_swing(2, meas[0], goals[0])
        used = est.params(2)  # the model this swing runs on, fixed until the next swing starts
        th, w, expected, res = meas[0].copy(), np.zeros(3), [], []
        for k in range(len(goals)):
            if k in (LIFT_OFF_TICKS, 60):
                # re-anchored on the last measurement, or the median of the last three carried
                # forward by the model's motion (th - r): the same within noise, not a spike
                th = th - np.median(np.array(res[-3:]), axis=0)
            th, w, _ = step(th, w, goals[k], used, GRAV)
            res.append(th - meas[k])
            expected.append(th.copy())
        fast = np.array([est.update(2, goals[k], meas[k], k >= 60).expected for k in range(len(goals))])
        assert np.allclose(fast, np.array(expected), atol=1e-12, rtol=0)
        assert np.array_equal(est.params(2), used)
        if seed == 0:
            assert np.array_equal(used, params)
    assert est.adaptation_updates(2) > 0 and not np.allclose(est.params(2), PARAMS)  # it did adapt
    est.reset_adaptation()
    assert np.array_equal(est.params(2), PARAMS)


def test_the_decision_fires_on_a_joint_that_stops_and_not_on_free_motion():
    cal = Calibration(np.full(3, 0.002), np.full(3, 0.01), np.full(3, 0.03), np.array([False, True, True]))
    est = FreeRunEstimator(FreeRunModel(PARAMS, GRAV, cal), adapt=False)
    goals = np.linspace([0.0, 0.4, 0.0], [0.0, -0.2, 0.3], 80)
    th, w = goals[0].copy(), np.zeros(3)
    est.start_swing(0, th, goals[0])
    hits = []
    for k in range(80):
        th, w, _ = step(th, w, goals[k], PARAMS, GRAV)
        meas = th.copy()
        if k >= 40:
            meas[1] = stop  # the femur is blocked from tick 40 on
        else:
            stop = th[1]
        if est.update(0, goals[k], meas, checking=True).contact:
            hits.append(k)
    assert hits and 40 <= hits[0] <= 43


def test_time_update_reports_microseconds_per_leg():
    model = FreeRunModel(PARAMS, GRAV, Calibration(np.zeros(3), np.ones(3), np.ones(3), np.ones(3, bool)),
                         psi_rms=PSI_RMS)
    for adapting in (True, False):
        us = time_update(model, 50, adapting=adapting, repeats=1, clock="cpu")
        assert math.isfinite(us) and us > 0


def test_the_shipped_default_model_loads_with_validation_and_serves_every_leg():
    model = FreeRunModel.load(registry.DEFAULT_OE_MODEL)
    assert model.leg == "LF" and model.calibration.checked.tolist() == [False, True, True]
    assert model.meta["calibration"] == "air-swing descents" and model.meta["air_swings"] > 0
    est = registry.make_estimator("oe", ROBOT)
    assert est.name == "oe" and len({id(e) for e in est.estimators}) == 6  # one state per leg
    assert all(e.adapt for e in est.estimators) and registry.OE_ADAPT  # adapting by default: see OE_ADAPT
    q = np.array([0.0, 0.3, -0.3])
    est.start_swing(4, q, q)
    assert len(est.update(4, q, q, False).expected) == 3


@pytest.mark.parametrize("argv, message", [
    (["--kind", "oe", "--air-swings", "-1"], "--air-swings must be 0 to"),
    (["--kind", "oe", "--air-swings", "100000"], "--air-swings must be 0 to"),
    (["--kind", "linear", "--air-swings", "5"], "--air-swings applies to oe"),
])
def test_train_refuses_bad_air_swing_counts(tmp_path, argv, message, scarab, error_line):
    log = tmp_path / "free.csv"
    log.write_text("# scarab-log v1 period=0.01 source=test\nt,set_coxa,set_femur,set_tibia,"
                   "meas_coxa,meas_femur,meas_tibia\n0,0,0,0,0,0,0\n")
    assert scarab("train", log, *argv, "-o", tmp_path / "m.model") == 2
    assert message in error_line()
    assert not (tmp_path / "m.model").exists()
