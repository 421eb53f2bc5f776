"""An adapted leg's decision levels come from its own free descents (estimator.oe_decision.own_levels_job,
SwingReplayAdaptation.own_levels): what `calibrate` gives on the held-out descents of its accepted
models, never above the trained levels, only once enough samples are in, and a contact is then
seen sooner without alarms on free swings. With them comes the push test (oe.upward_push), which
sees a push up and inward that the joints alone miss.

Same synthetic plant as test_oe_adaptation (a free-run model with known parameters); the trained
model's levels are calibrated on noisier free swings than the leg then shows, the situation of a
leg whose adapted model fits it better than the trained one fitted the air swings."""
import numpy as np
from test_oe_adaptation import (
    ASCENT,
    calibrated_model,
    run_swing,
    spring_leg,
    swing,
)

from estimator.freerun_adapt import LEVEL_SAMPLES
from estimator.oe import FreeRunEstimator
from estimator.oe_decision import H_MIN, calibrate, cusum_peaks, default_lever, upward_push

NOISY = 0.002  # rad: the free swings the trained levels are calibrated on
PLANT = spring_leg()


MODEL = calibrated_model(noise=NOISY)
TRAINED_LEVELS = (MODEL.calibration.drift, MODEL.calibration.cusum_h, MODEL.calibration.r_max)


TOUCHDOWN = 30  # descent tick at which the adaptation swings touch down


def adapted_estimator(n_swings):
    """n swings of the changed leg, each touching down late in its descent, as when walking (a
    swing without a detection gives no descent to learn from)."""
    est = FreeRunEstimator(MODEL, adapt=True)
    for s in range(n_swings):
        blocked_detection(est, s, TOUCHDOWN)
    return est


def descent_detection(est, q0, goals, meas):
    """Tick of the descent at which the estimator first flags a contact on this swing, or None."""
    est.start_swing(0, q0, goals[0])
    for k in range(len(goals)):
        if est.update(0, goals[k], meas[k], k >= ASCENT).contact:
            return k - ASCENT
    return None


def blocked_detection(est, seed, block_at=10, give=0.0):
    """Tick of the descent at which the estimator flags a foot held from `block_at` on, or None.
    give: the part of its free motion femur and tibia still make (a soft, compliant contact)."""
    q0, goals, meas = swing(PLANT, seed)
    meas = meas.copy()
    k0 = ASCENT + block_at
    meas[k0:, 1:] = meas[k0, 1:] + give * (meas[k0:, 1:] - meas[k0, 1:])
    return descent_detection(est, q0, goals, meas)


def test_levels_stay_trained_until_enough_free_descent_samples():
    few = LEVEL_SAMPLES // TOUCHDOWN  # fewer free descent samples than that (the first has no held-out)
    est = adapted_estimator(few)
    assert est.adaptation(0).stats["accepted"] > 0
    assert est.adaptation(0).own_levels is None
    for got, trained in zip(est.levels(0), TRAINED_LEVELS):
        assert got == trained.tolist()
    assert est.push_levels(0) is None  # the push test waits for the leg's own levels


def test_own_levels_are_calibrate_on_held_out_descents_and_never_above_trained():
    est = adapted_estimator(40)
    ad = est.adaptation(0)
    while ad.busy:  # the last swing's update and levels done: own_levels are those of `descents`
        ad.work()
    assert ad.own_levels is not None
    assert sum(len(d) for d in ad.descents) >= LEVEL_SAMPLES
    assert sum(len(d) for d in ad.descents[1:]) < LEVEL_SAMPLES  # the newest descents only
    lever = default_lever()
    ref = calibrate([np.array([r for r, _ in d]) for d in ad.descents],
                    [lever.directions(np.array([th for _, th in d])) for d in ad.descents])
    est.start_swing(0, np.array([0.0, 0.3, -0.3]), np.array([0.0, 0.3, -0.3]))  # levels apply from a swing start
    for got, own, trained in zip(est.levels(0), (ref.drift, ref.cusum_h, ref.r_max), TRAINED_LEVELS):
        np.testing.assert_allclose(got, np.minimum(own, trained), rtol=1e-9)
    drift = np.array(est.levels(0)[0])
    assert (drift[1:] < 0.8 * TRAINED_LEVELS[0][1:]).all(), (drift, TRAINED_LEVELS[0])  # the leg is quieter
    # the push test's levels: calibrate's rule on the upward push of the same descents
    push = [np.array([[upward_push(r, th, lever.femur, lever.tibia)] for r, th in d]) for d in ad.descents]
    size = np.abs(np.concatenate(push))
    drift_p = np.quantile(size, 0.99)
    h_p = max(1.5 * cusum_peaks(push, np.array([drift_p]))[0], H_MIN)
    np.testing.assert_allclose(est.push_levels(0), (drift_p, h_p, max(1.3 * size.max(), H_MIN)), rtol=1e-9)
    est.reset_adaptation()
    assert est.levels(0)[0] == TRAINED_LEVELS[0].tolist()
    assert est.push_levels(0) is None


def test_own_levels_see_a_contact_sooner_and_raise_no_alarm_on_free_swings():
    est = adapted_estimator(40)
    trained_only = FreeRunEstimator(MODEL, adapt=False)
    trained_only._models[0] = est.adaptation(0).accepted  # same adapted model, trained levels
    sooner = 0
    for seed in range(300, 312):
        # a contact that grows a few mrad a tick, as a touchdown on the robot does
        own, trained = blocked_detection(est, seed, give=0.85), blocked_detection(trained_only, seed, give=0.85)
        assert own is not None and trained is not None
        assert 10 <= own <= trained, (own, trained)  # never before the block
        sooner += own < trained
    assert sooner >= 6, sooner
    assert sum(run_swing(est, 0, swing(PLANT, 900 + s)) for s in range(30)) == 0


def test_the_float_quantile_is_numpys():
    from estimator.oe_decision import _quantile

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 520):
        v = rng.normal(size=n).tolist()
        for q in (0.0, 0.5, 0.99, 1.0):
            assert abs(_quantile(v, q) - np.quantile(v, q)) < 1e-12


def frozen_copy(est, push: bool):
    """A non-adapting estimator on `est`'s adapted model and own levels, with or without its
    push test."""
    out = FreeRunEstimator(MODEL, adapt=False)
    out._models[0] = est.adaptation(0).accepted
    out._levels[0] = est.levels(0)
    if push:
        out._push[0] = est.push_levels(0)
    return out


def pushed_detection(est, seed, force, push_at=10):
    """Descent tick of the detection when, from descent tick `push_at` on, the ground pushes the
    foot with a force growing by `force` = (F_rho, F_z) a tick; the joints deflect by J^T F."""
    from test_oe_foot_lever import foot_jacobian

    q0, goals, meas = swing(PLANT, seed)
    meas = meas.copy()
    k0 = ASCENT + push_at
    for k in range(k0, len(goals)):
        meas[k, 1:] += (k - k0 + 1) * foot_jacobian(meas[k]).T @ np.asarray(force)
    return descent_detection(est, q0, goals, meas)


def test_a_push_up_and_inward_is_seen_by_the_push_test_where_the_joints_alone_miss_it():
    """A bump's edge pushes the foot inward as much as up: the tibia turns against its vertical
    lever and the per-joint rule sees nothing for many ticks; the push test sees it within a few.
    A straight push up is seen as soon either way, and free swings raise no alarm."""
    est = adapted_estimator(40)
    assert est.push_levels(0) is not None
    with_push, joints_only = frozen_copy(est, push=True), frozen_copy(est, push=False)
    missed = 0
    for seed in range(300, 312):
        k = pushed_detection(with_push, seed, (-0.04, 0.02))
        assert k is not None and 10 <= k <= 16, k
        k_joints = pushed_detection(joints_only, seed, (-0.04, 0.02))
        missed += k_joints is None or k_joints > 25
        up = pushed_detection(with_push, seed, (0.0, 0.02))
        assert up == pushed_detection(joints_only, seed, (0.0, 0.02)) and up <= 16, up
    assert missed >= 8, missed
    assert sum(run_swing(with_push, 0, swing(PLANT, 900 + s)) for s in range(30)) == 0


def test_no_push_test_where_the_tibia_is_not_a_checked_joint():
    """The push reads femur and tibia together; a model that checks only the femur never runs it."""
    from dataclasses import replace

    from estimator.oe import FreeRunModel

    cal = replace(MODEL.calibration, checked=np.array([False, True, False]))
    femur_only = FreeRunModel(MODEL.params, MODEL.grav, cal, psi_rms=MODEL.psi_rms)
    est = FreeRunEstimator(femur_only, adapt=True)
    for s in range(40):
        blocked_detection(est, s, TOUCHDOWN)
    assert est.adaptation(0).own_levels is not None
    assert est.push_levels(0) is None
