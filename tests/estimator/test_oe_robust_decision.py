"""Robust decisions (issue 16 item 4): a one-tick reading spike is never a touchdown by itself,
while a step in the error still is within the latency budget; a leg whose model is suddenly off
decides on wider levels until its adaptation has caught up, then on its own again.

Same synthetic plant as test_oe_adaptation (a free-run model with known parameters, readings with
a little noise); a spike is one reading off by whole AX-12 ticks for one tick only."""
import numpy as np
import pytest
from test_oe_adaptation import ASCENT, MODEL, TRAINED, swing
from test_oe_own_levels import TRAINED_LEVELS, adapted_estimator, blocked_detection, descent_detection

from estimator.freerun_adapt import MAX_GUARDED
from estimator.oe import LIFT_OFF_TICKS, FreeRunEstimator
from estimator.oe_decision import default_lever, directional, upward_push
from hal.ax12 import RAD_PER_TICK

LATENCY_BUDGET = 2  # ticks: the median latency the contact benchmark allows
SEEDS = range(40, 46)


def spiked(sw, tick, joint, ticks):
    q0, goals, meas = sw
    meas = meas.copy()
    meas[tick, joint] += ticks * RAD_PER_TICK
    return q0, goals, meas


def spike_swings(sizes):
    """Free swings with one spike each: every joint, both ways, in the descent (early, middle,
    late), on the sample the descent re-anchors on and on the lift-off re-anchor's."""
    for seed in SEEDS:
        sw = swing(TRAINED, seed)
        for tick in (LIFT_OFF_TICKS - 1, ASCENT - 1, ASCENT, ASCENT + 7, ASCENT + 20, ASCENT + 35):
            for joint in range(3):
                for ticks in sizes:
                    for sign in (1, -1):
                        yield (seed, tick, joint, sign * ticks), spiked(sw, tick, joint, sign * ticks)


def test_the_free_swings_raise_no_alarm_without_spikes():
    est = FreeRunEstimator(MODEL, adapt=False)
    assert all(descent_detection(est, *swing(TRAINED, seed)) is None for seed in SEEDS)


def test_a_spike_beyond_what_the_joint_moves_in_a_tick_is_never_a_touchdown():
    """Any leg: 8 to 40 ticks is more than these joints move in a tick (up to ~5 ticks here)."""
    est = FreeRunEstimator(MODEL, adapt=False)
    hits = [case for case, sw in spike_swings((8, 15, 40)) if descent_detection(est, *sw) is not None]
    assert not hits, hits[:10]


def spiky_leg():
    """An estimator whose leg 0 has shown its readings spike (a swing with one 40-tick spike)."""
    est = FreeRunEstimator(MODEL, adapt=False)
    descent_detection(est, *spiked(swing(TRAINED, 7), ASCENT - 30, 1, 40))
    assert 0 in est._spiky
    return est


def test_on_a_leg_whose_readings_spike_no_spike_of_any_size_is_a_touchdown():
    """A spike within what the joint moves in a tick looks like a contact's first sample; on a leg
    whose readings have spiked the decision waits for a second sample over the drift."""
    est = spiky_leg()
    hits = [case for case, sw in spike_swings((2, 3, 5, 8, 40)) if descent_detection(est, *sw) is not None]
    assert not hits, hits[:10]


@pytest.mark.parametrize("spiky", [False, True])
@pytest.mark.parametrize("ticks", [3, 6, 12, 40])
def test_a_step_in_the_error_is_a_touchdown_within_the_latency_budget(spiky, ticks):
    """From descent tick 12 on the femur reads `ticks` higher than the free leg, for good: the
    ground holding the foot up (the way the femur's lever counts it). A spike is the same step
    for one tick."""
    lever = default_lever()
    for seed in SEEDS:
        q0, goals, meas = swing(TRAINED, seed)
        k0 = ASCENT + 12
        est = spiky_leg() if spiky else FreeRunEstimator(MODEL, adapt=False)
        assert directional(np.array([0.0, -1.0, 0.0]), lever.directions(meas[k0]))[1] > 0  # contact-way
        stepped = meas.copy()
        stepped[k0:, 1] += ticks * RAD_PER_TICK
        hit = descent_detection(est, q0, goals, stepped)
        assert hit is not None and 12 <= hit <= 12 + LATENCY_BUDGET, (seed, hit)


def test_a_blocked_foot_is_still_seen_on_a_leg_whose_readings_spike():
    for est in (FreeRunEstimator(MODEL, adapt=False), spiky_leg()):
        for seed in range(300, 306):
            q0, goals, meas = swing(TRAINED, seed)
            meas = meas.copy()
            meas[ASCENT + 10:, 1:] = meas[ASCENT + 10, 1:]  # femur and tibia held from descent tick 10
            hit = descent_detection(est, q0, goals, meas)
            assert hit is not None and 10 <= hit <= 10 + LATENCY_BUDGET + 1, (seed, hit)


# --- a leg whose model is suddenly off ------------------------------------------------------------


def off_model_swing(est, seed, push_over_drift=1.5):
    """Start a swing of `est`'s leg 0 and return readings for it that its model no longer fits:
    from descent tick 2 on, the tibia reads behind the model against its foot lever (the way no
    contact turns it) by twice the largest free residual its levels were set on, and the femur
    against its lever too, by what makes the upward push read `push_over_drift` times its drift
    (a push test that accumulates slowly, as on the rubber(t) legs of the contact benchmark)."""
    import math

    from test_oe_own_levels import PLANT

    from estimator.oe import R_MAX_SAFETY

    q0, goals, meas = swing(PLANT, seed)
    est.start_swing(0, q0, goals[0])
    probe = FreeRunEstimator(est.model, adapt=False)  # the same model, run on the same goals
    probe._models[0] = est._model(0)
    probe.start_swing(0, q0, goals[0])
    expected = [probe.update(0, goals[k], meas[k], k >= ASCENT).expected for k in range(len(goals))]
    lever = default_lever()
    drift_p = est.push_levels(0)[0]
    big = 2.0 * est.levels(0)[2][2] / R_MAX_SAFETY
    out = meas.copy()
    for k in range(ASCENT + 2, len(goals)):
        th = expected[k]
        ct, cft = math.cos(th[2]), math.cos(th[1] + th[2])
        kf, kt = -cft / ct, -(lever.femur * math.sin(th[1]) / lever.tibia - cft) / ct  # push = kf r1 + kt r2
        r2 = big * np.sign(lever.directions(th)[2])
        r1 = (push_over_drift * drift_p - kt * r2) / kf
        out[k] = th - np.array([0.0, r1, r2])
        assert (directional(np.array([0.0, r1, r2]), lever.directions(th))[1:] < 0).all()  # both the other way
    return goals, out


OFF_MODEL_SEEDS = (602, 613, 621, 640, 641, 654)  # swings whose tibia lever stays clear (> 0.3) all descent


def run_started(est, goals, meas):
    for k in range(len(goals)):
        if est.update(0, goals[k], meas[k], k >= ASCENT).contact:
            return k - ASCENT
    return None


def test_the_push_test_is_off_for_a_descent_that_shows_the_model_does_not_fit():
    """Femur and tibia both turned the way no contact turns them, beyond anything free motion
    showed, and the push test (both joints read as one force) takes it for a push up: it is off
    for that swing, and on again for the next, whose foot it sees held at once."""
    est = adapted_estimator(40)
    est.adaptation(0).finish()
    assert est.push_levels(0) is not None  # the leg decides on its own levels, push test included
    for seed in OFF_MODEL_SEEDS:
        goals, meas = off_model_swing(est, seed)
        assert run_started(est, goals, meas) is None, seed
        assert est.push_suspended(0)
        hit = blocked_detection(est, 610 + seed, block_at=10)
        assert not est.push_suspended(0) and 10 <= hit <= 10 + LATENCY_BUDGET, (seed, hit)


def test_the_same_readings_raise_the_push_test_when_it_stays_on():
    """What switching it off prevents: the push test on the same readings, kept on."""
    est = adapted_estimator(40)
    est.adaptation(0).finish()
    lever = default_lever()
    fired = 0
    for seed in OFF_MODEL_SEEDS:
        goals, meas = off_model_swing(est, seed)
        drift_p, h_p, r_max_p = est.push_levels(0)
        s = 0.0
        for k in range(len(goals)):
            e = est.update(0, goals[k], meas[k], k >= ASCENT)
            if k >= ASCENT:
                p = upward_push(list(e.error), list(e.expected), lever.femur, lever.tibia)
                s = max(0.0, s + p - drift_p)
                if s > h_p or p > r_max_p:
                    fired += 1
                    break
    assert fired == 6, fired


def touching_down(est, plant, seed, at=30):
    """One swing of `plant` whose foot is held from descent tick `at` on; the descent tick of the
    detection, or None. Each swing's adaptation job is done before the next swing starts (as the
    daemon's adaptation worker does it)."""
    q0, goals, meas = swing(plant, seed)
    meas = meas.copy()
    meas[ASCENT + at:, 1:] = meas[ASCENT + at, 1:]
    hit = descent_detection(est, q0, goals, meas)
    est.adaptation(0).finish()
    return hit


def test_after_a_sudden_change_the_levels_widen_to_the_trained_ones_and_come_back():
    """A leg the trained model describes, with its own levels, suddenly gets a strong band on the
    femur. Every candidate then loses on the old segment, where the trained model does far better
    than on the new ones: after MAX_GUARDED such refusals in a row the adaptation takes it for a
    change, lets the next one in, restarts its covariance and drops the leg's own levels (set on
    the leg as it was). The leg decides on the wider trained levels until its new free descents
    hold enough samples, then on its own again, and its touchdowns are seen in time."""
    from test_oe_adaptation import spring_leg
    from test_oe_own_levels import MODEL as NOISY_MODEL

    est = FreeRunEstimator(NOISY_MODEL, adapt=True)
    for s in range(40):
        touching_down(est, TRAINED, s)
    ad = est.adaptation(0)
    assert ad.own_levels is not None and est.levels(0)[0][1] < TRAINED_LEVELS[0][1]  # its own, narrower
    changed = spring_leg(k=0.003, rest=1.0)
    history = []
    for s in range(30):
        hit = touching_down(est, changed, 700 + s)
        history.append((hit, ad.stats.get("changes", 0), est.levels(0)[0][1] == TRAINED_LEVELS[0][1],
                        est.push_levels(0) is not None))
    first = next((i for i, h in enumerate(history) if h[1]), None)
    assert first is not None and first <= MAX_GUARDED + 1, history
    assert history[first][1] == 1 and all(h[1] == 1 for h in history[first:]), history  # one change, seen once
    # widened: from the next swing on the trained levels, no push test ...
    assert history[first + 1][2] and not history[first + 1][3], history
    # ... and back to its own levels, narrower than trained, once the new descents hold enough
    assert not history[-1][2] and history[-1][3] and est.levels(0)[0][1] < TRAINED_LEVELS[0][1], history
    # caught up: the last swings' touchdowns (held from descent tick 30) seen within the budget
    assert all(h[0] is not None and 30 <= h[0] <= 30 + LATENCY_BUDGET for h in history[-10:]), history


def test_a_leg_that_stays_as_trained_sees_no_change():
    """Candidates that only fit the noise of a leg the trained model still describes are refused
    without counting towards a change (the trained model does as well on the new segments)."""
    from test_oe_own_levels import MODEL as NOISY_MODEL

    est = FreeRunEstimator(NOISY_MODEL, adapt=True)
    for s in range(60):
        touching_down(est, TRAINED, s)
    assert est.adaptation(0).stats.get("changes", 0) == 0, est.adaptation(0).stats


def test_a_free_descent_beyond_the_levels_widens_the_next_swing_until_one_stays_within():
    """The levels scale as the residual does: after a swing whose free descent (before its
    touchdown) went beyond what the levels were set on, the next swing decides on levels wider by
    as much; after a swing that stayed within them, on its own again. A touchdown is still seen
    in time on the widened levels."""
    est = FreeRunEstimator(MODEL, adapt=False)
    drift, h, r_max = (np.array(v) for v in est.levels(0))
    lever = default_lever()

    def touchdown(seed, lean=0.0, at=30):
        """A swing held from descent tick `at` on; on descent ticks 10-19 the femur reads `lean`
        x its drift the way a contact turns it (a leg its model no longer fits: not enough to stop
        it)."""
        q0, goals, meas = swing(TRAINED, seed)
        meas = meas.copy()
        sign = np.sign(lever.directions(meas[ASCENT + 10])[1])
        meas[ASCENT + 10:ASCENT + 20, 1] += sign * lean * drift[1]  # measured above the model: contact-way
        meas[ASCENT + at:, 1:] = meas[ASCENT + at, 1:]
        return descent_detection(est, q0, goals, meas)

    assert touchdown(50) is not None and est.widening(0) == 1.0
    hit = touchdown(51, lean=0.9)  # within the drift: the free descent stays within the levels
    assert hit is not None and hit >= 30 and est.widening(0) == 1.0
    # over the drift for ten ticks: its CUSUM beyond the largest free one (h / H_SAFETY), not over h
    hit = touchdown(52, lean=1.0 + 0.85 * h[1] / 10 / drift[1])
    assert hit is not None and hit >= 30, hit
    hit = touchdown(53)  # the next swing: wider levels, its touchdown still in time
    w = est.widening(0)
    assert w > 1.2, w
    np.testing.assert_allclose(est.decision_levels(0)[1], w * h)
    assert 30 <= hit <= 30 + LATENCY_BUDGET, hit
    touchdown(54)
    assert est.widening(0) == 1.0  # the last free descent stayed within: its own levels again


# --- a worn sensor's flicker is no spike ----------------------------------------------------------


def coxa_still_swing(plant, seed, worn=False):
    """`swing` with the coxa's goal held at its start; worn: read as a worn potentiometer does,
    0.45 tick of noise, then whole ticks."""
    from test_oe_adaptation import respond
    from test_oe_misfit_baseline import read

    q0, goals, _ = swing(plant, seed, noise=0.0)
    goals = goals.copy()
    goals[:, 0] = q0[0]
    rng = np.random.default_rng(seed)
    if worn:
        return q0, goals, read(respond(plant, q0, goals, rng, 0.45 * RAD_PER_TICK))
    return q0, goals, respond(plant, q0, goals, rng)


def test_a_worn_sensors_flicker_does_not_put_the_leg_on_two_samples(monkeypatch):
    """On a leg whose levels were set on a flickering reading, a still joint's reading that flicks
    a tick up, then a tick and a half down, is a one-tick spike to the spike test (it left the
    sample before by more than two ticks and the joint's motion, and came back), but its residual
    stays inside the free range the levels were set on: the leg keeps deciding on one sample. A
    spike beyond that range puts it on two."""
    import estimator.oe as oe
    from test_oe_adaptation import calibrated_model

    worn = calibrated_model(swing_of=lambda plant, seed: coxa_still_swing(plant, seed, worn=True))
    seen = []  # what the spike test said on every tick of the swings below
    real = oe.spike_joint

    def counted(*args):
        seen.append(real(*args))
        return seen[-1]

    monkeypatch.setattr(oe, "spike_joint", counted)
    est = FreeRunEstimator(worn, adapt=False)
    for seed in SEEDS:
        q0, goals, meas = coxa_still_swing(TRAINED, seed)
        k = ASCENT + 20
        meas[k - 1, 0] += RAD_PER_TICK
        meas[k, 0] -= 1.5 * RAD_PER_TICK
        assert descent_detection(est, q0, goals, meas) is None, seed
    assert seen.count(0) == len(SEEDS)  # each flicker seen as a spike of the coxa
    assert 0 not in est._spiky
    q0, goals, meas = coxa_still_swing(TRAINED, 7)
    meas[ASCENT + 20, 0] += 40 * RAD_PER_TICK
    descent_detection(est, q0, goals, meas)
    assert 0 in est._spiky
