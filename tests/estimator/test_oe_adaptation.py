"""Online adaptation of the oe estimator from the free part of finished swings
(estimator.freerun_adapt): it helps a changed leg, leaves an unchanged one no worse, refuses a
segment that holds contact, and keeps the parameters in their projection region.

The plant here is a free-run model itself (freerun.step with known parameters), so "the leg
changed" is exact: a spring shows as a position coefficient and a bias on the femur."""
import numpy as np

from estimator.oe import NEVER, replace_calibration
from estimator.freerun import GravityShape, LegModel, step
from estimator.freerun_adapt import (DESCENT_WEIGHT, MAX_GUARDED, FreeSegment, SwingReplayAdaptation,
                                     free_run_sse)
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.oe_decision import calibrate, default_lever
from gait.robot import load_robot

GRAV = GravityShape.from_robot(load_robot())
TRAINED = np.array([
    [0.75, -0.02, 0.08, 0.0, -0.0004, 0.0, 0.0],
    [0.74, -0.03, 0.10, 0.007, -0.0009, 0.0001, -0.0003],
    [0.74, -0.03, 0.10, 0.013, -0.0009, -0.0001, 0.0],
])
PSI_RMS = np.array([  # order of the shipped model's sensitivity scales
    [0.013, 0.06, 0.06, 0.0, 3.1, 1.2, 4.9],
    [0.085, 0.18, 0.36, 0.61, 9.0, 8.7, 10.7],
    [0.063, 0.15, 0.26, 0.12, 7.4, 4.3, 8.5],
])
ASCENT, DESCENT = 90, 40
NOISE = 0.0005


def spring_leg(k=0.0003, rest=2.0):
    """The trained leg plus a band pulling the femur towards `rest` (velocity += k (rest - th))."""
    p = TRAINED.copy()
    p[1, 5] -= k
    p[1, 6] += k * rest
    return p


def swing(plant, seed, noise=NOISE):
    """A triangular swing in joint space (up to an apex, down again) and the plant's free response."""
    rng = np.random.default_rng(seed)
    q0 = np.array([0.0, 0.3, -0.3]) + rng.uniform(-0.1, 0.1, 3)
    apex = q0 + np.array([rng.uniform(-0.2, 0.2), rng.uniform(0.5, 0.8), rng.uniform(-0.4, -0.2)])
    end = q0 + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, -0.05), rng.uniform(0.0, 0.1)])
    up = np.linspace(q0, apex, ASCENT)
    down = np.linspace(apex, end, DESCENT + 1)[1:]
    goals = np.concatenate([up, down])
    return q0, goals, respond(plant, q0, goals, rng, noise)


def respond(plant, q0, goals, rng, noise=NOISE):
    """The plant's free response to `goals` from rest at q0, read with `noise` (rad) from `rng`."""
    th, w = q0.copy(), np.zeros(3)
    meas = np.empty_like(goals)
    for k in range(len(goals)):
        th, w, _ = step(th, w, goals[k], plant, GRAV)
        meas[k] = th + rng.normal(0, noise, 3)
    return meas


def run_swing(est, leg, sw):
    """One swing through the estimator; True if it stopped early (every swing here is free)."""
    q0, goals, meas = sw
    est.start_swing(leg, q0, goals[0])
    for k in range(len(goals)):
        if est.update(leg, goals[k], meas[k], k >= ASCENT).contact:
            return True
    return False


def calibrated_model(noise=NOISE, swing_of=None):
    """The trained model with its decision calibrated on free swings of the unchanged leg
    (measurement noise `noise`, rad; `swing_of(plant, seed)` -> (q0, goals, meas) makes them
    instead, if given)."""
    swing_of = swing_of or (lambda plant, seed: swing(plant, seed, noise=noise))
    probe = FreeRunEstimator(replace_calibration(FreeRunModel(TRAINED, GRAV, None, psi_rms=PSI_RMS), NEVER),
                             adapt=False)
    lever = default_lever()
    res, dirs = [], []
    for seed in range(30):
        q0, goals, meas = swing_of(TRAINED, 1000 + seed)
        probe.start_swing(0, q0, goals[0])
        r, v = [], []
        for k in range(len(goals)):
            e = probe.update(0, goals[k], meas[k], k >= ASCENT)
            if k >= ASCENT:
                r.append(np.array(e.error))
                v.append(lever.directions(e.expected))
        res.append(np.array(r))
        dirs.append(np.array(v))
    return FreeRunModel(TRAINED, GRAV, calibrate(res, dirs), psi_rms=PSI_RMS)


MODEL = calibrated_model()


def total_sse(model, seg, descent_out=None, descent_weight=1.0):
    gen = free_run_sse(model, seg, descent_out, descent_weight)
    while True:
        try:
            next(gen)
        except StopIteration as done:
            return done.value


def segment_of(sw, descent_free=DESCENT):
    """A FreeSegment as the estimator would record it (from the lift-off re-anchor on)."""
    from estimator.oe import LIFT_OFF_TICKS

    q0, goals, meas = sw
    # the live run's state at the lift-off re-anchor: position measured, velocity the model's
    th, w = q0.copy(), np.zeros(3)
    for k in range(LIFT_OFF_TICKS):
        th, w, _ = step(th, w, goals[k], TRAINED, GRAV)
    end = ASCENT + descent_free
    g, m = goals[LIFT_OFF_TICKS:end], meas[LIFT_OFF_TICKS:end]
    return FreeSegment(tuple(map(tuple, g.tolist())), tuple(map(tuple, m.tolist())),
                       tuple(meas[LIFT_OFF_TICKS - 1].tolist()), tuple(w.tolist()), ASCENT - LIFT_OFF_TICKS)


def held_swing(plant, seed, from_tick=5):
    """A swing of `plant` whose foot is held from descent tick `from_tick` on (a missed or late
    contact the segment still holds)."""
    q0, goals, meas = swing(plant, seed, noise=0.0)
    meas = meas.copy()
    meas[ASCENT + from_tick:, 1:] = meas[ASCENT + from_tick, 1:]
    return q0, goals, meas


def test_a_leg_with_a_spring_stops_early_less_often_once_adapted():
    plant = spring_leg()
    test_swings = [swing(plant, 500 + s) for s in range(20)]
    vanilla = FreeRunEstimator(MODEL, adapt=False)
    before = sum(run_swing(vanilla, 0, sw) for sw in test_swings)
    adapted = FreeRunEstimator(MODEL, adapt=True)
    for s in range(40):  # about a minute of walking for one leg
        run_swing(adapted, 0, swing(plant, s))
    after = sum(run_swing(adapted, 0, sw) for sw in test_swings)
    assert before >= 10, before  # the spring does make the trained model stop early
    assert after <= before // 3, (before, after)
    assert adapted.adaptation(0).stats["accepted"] > 0


def test_an_unchanged_leg_does_not_get_worse():
    est = FreeRunEstimator(MODEL, adapt=True)
    for s in range(40):
        run_swing(est, 0, swing(TRAINED, s))
    ad = est.adaptation(0)
    fresh = [segment_of(swing(TRAINED, 700 + s)) for s in range(10)]
    sse_trained = sum(total_sse(LegModel(TRAINED, GRAV), seg) for seg in fresh)
    sse_adapted = sum(total_sse(ad.accepted, seg) for seg in fresh)
    # the noise it fitted costs at most a few per cent on fresh free motion (measured 0.8 %)
    assert sse_adapted <= 1.02 * sse_trained, (sse_adapted, sse_trained)
    assert sum(run_swing(est, 0, swing(TRAINED, 800 + s)) for s in range(20)) == 0  # no early stop


def test_a_segment_that_holds_contact_is_refused():
    ad = SwingReplayAdaptation(LegModel(TRAINED, GRAV), PSI_RMS)
    ad.submit(segment_of(swing(TRAINED, 1, noise=0.0)))
    ad.finish()
    assert ad.stats["accepted"] == 1  # a clean segment: no worse than trained (it is the plant)
    before = [list(r) for r in ad.accepted.rows]
    ad.submit(segment_of(held_swing(TRAINED, 2)))  # a missed contact, as if the segment were free
    ad.finish()
    assert ad.last_decision["accepted"] is False, ad.last_decision
    assert ad.stats["refused"] == 1 and ad.accepted.rows == before


def adapted_to(plant, swings=12):
    ad = SwingReplayAdaptation(LegModel(TRAINED, GRAV), PSI_RMS)
    for s in range(swings):
        ad.submit(segment_of(swing(plant, 100 + s)))
        ad.finish()
    return ad


def test_a_contact_the_trained_model_cannot_rule_out_is_refused_against_the_accepted_one():
    # A strong band: the trained model is so far off that a candidate which learned a held foot
    # still beats it; the accepted model, adapted to the band, shows the contact for what it is
    plant = spring_leg(k=0.003, rest=1.0)
    ad = adapted_to(plant)
    assert ad.stats["accepted"] >= 10
    before = [list(r) for r in ad.accepted.rows]
    ad.submit(segment_of(held_swing(plant, 7)))
    ad.finish()
    d = ad.last_decision
    assert d["candidate_held_out"] <= d["trained_held_out"], d  # the trained model alone lets it in
    assert d["accepted"] is False and ad.stats["guarded"] == 1, d
    assert ad.accepted.rows == before


def test_a_leg_that_changes_again_is_followed_after_a_few_guarded_refusals():
    ad = adapted_to(spring_leg(k=0.003, rest=1.0))
    changed = spring_leg(k=0.003, rest=3.0)  # the band moved: every old segment is now wrong
    sse_before = total_sse(ad.accepted, segment_of(swing(changed, 900)), descent_weight=DESCENT_WEIGHT)
    accepted = ad.stats["accepted"]
    n = MAX_GUARDED + 6
    for s in range(n):
        ad.submit(segment_of(swing(changed, 300 + s)))
        ad.finish()
    assert ad.stats["guarded"] >= 1  # the change did look like a contact at first
    assert ad.stats["accepted"] - accepted >= n - (MAX_GUARDED + 1), ad.stats
    sse_after = total_sse(ad.accepted, segment_of(swing(changed, 900)), descent_weight=DESCENT_WEIGHT)
    # measured 7.97 -> 4.64 (without the guard 3.34: the projection region bounds both)
    assert sse_after < 0.8 * sse_before, (sse_before, sse_after)


def test_acceptance_weighs_the_descent_as_the_fit_does():
    # The decision runs on the descent, so candidate and trained model are compared on the error
    # the fit minimises, the descent weighing DESCENT_WEIGHT: on the plain error (~2/3 ascent) a
    # candidate that lost on the descent got in (freerun_adapt's acceptance, the measured case)
    seg = segment_of(swing(spring_leg(), 3))
    trained = LegModel(TRAINED, GRAV)
    descent = []
    plain = total_sse(trained, seg, descent)
    assert len(descent) == DESCENT
    on_descent = sum(sum(x * x for x in r) for r, _ in descent)
    assert 0 < on_descent < plain
    weighed = total_sse(trained, seg, descent_weight=DESCENT_WEIGHT)
    assert np.isclose(weighed, plain + (DESCENT_WEIGHT - 1) * on_descent, rtol=1e-12)
    ad = SwingReplayAdaptation(LegModel(TRAINED, GRAV), PSI_RMS)
    ad.submit(seg)
    ad.finish()
    assert np.isclose(ad.last_decision["trained"], weighed, rtol=1e-12)
    assert ad.last_decision["accepted"]  # the spring leg's segment teaches a better model
    assert np.isclose(ad.last_decision["candidate"], total_sse(ad.accepted, seg, descent_weight=DESCENT_WEIGHT), rtol=1e-12)


def test_parameters_stay_in_the_projection_region():
    plant = spring_leg(k=0.02, rest=3.0)  # far more than the region allows
    est = FreeRunEstimator(MODEL, adapt=True)
    for s in range(30):
        run_swing(est, 0, swing(plant, s))
    ad = est.adaptation(0)
    p = np.array(ad.accepted.rows)
    lo, hi = np.array(ad.lower), np.array(ad.upper)
    assert ad.stats["accepted"] > 0
    assert (p >= lo - 1e-15).all() and (p <= hi + 1e-15).all()
    assert np.isclose(p, lo).any() or np.isclose(p, hi).any()  # it did push against the bound
    assert np.array_equal(p[:, 1:3], TRAINED[:, 1:3])  # the servo-loop gains are never adapted
