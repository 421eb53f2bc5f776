"""A femur band after a sudden change (issue 16 item 4): the leg's model leads it, its femur
channel sits far on the side no contact turns it through the whole descent, and a touchdown
must first undo that misfit. The decision measures each channel from its misfit baseline
(`oe_decision.misfit_step`), so the first swing after the change, before any adaptation, finds
the touchdown within the latency budget, while the band's free descents raise no alarm and a
leg its model fits decides as without the baseline.

Same synthetic plant as test_oe_adaptation (a free-run model with known parameters), read at
the AX-12's 10-bit resolution (1 tick = 5.1 mrad), and the decision levels calibrated on free
swings read the same way, as the trained levels are on real readings."""
import numpy as np
import pytest
from test_oe_adaptation import ASCENT, TRAINED, calibrated_model, swing

import estimator.oe as oe
from estimator.oe import FreeRunEstimator
from estimator.oe_decision import lever_signed
from hal.ax12 import RAD_PER_TICK

LATENCY_BUDGET = 2  # ticks: the median latency the contact benchmark allows
SEEDS = range(40, 46)
BLOCK_AT = (12, 20, 30)  # descent ticks at which the foot is held (the band's misfit is in by 10)


def read(meas):
    """Positions as the AX-12 reports them: whole ticks."""
    return np.round(meas / RAD_PER_TICK) * RAD_PER_TICK


def read_swing(plant, seed):
    q0, goals, meas = swing(plant, seed)
    return q0, goals, read(meas)


def band(bias, k=0.0, rest=0.0):
    """The trained leg with a band on the femur: per-tick velocity += bias + k (rest - th)."""
    p = TRAINED.copy()
    p[1, 5] -= k
    p[1, 6] += k * rest + bias
    return p


BANDS = {"pull": band(-0.006), "spring": band(-0.006, 0.0005, -1.0), "weak": band(-0.004)}


MODEL = calibrated_model(swing_of=read_swing)  # levels calibrated on free swings read in whole ticks


def detection(q0, goals, meas):
    """Descent tick of the first contact a fresh estimator on the trained model flags (the first
    swing after the change: nothing adapted yet), or None."""
    est = FreeRunEstimator(MODEL, adapt=False)
    est.start_swing(0, q0, goals[0])
    for k in range(len(goals)):
        if est.update(0, goals[k], meas[k], k >= ASCENT).contact:
            return k - ASCENT
    return None


def blocked(sw, at):
    """The same swing with the foot held from descent tick `at` on (femur and tibia stay)."""
    q0, goals, meas = sw
    meas = meas.copy()
    k0 = ASCENT + at
    meas[k0:, 1:] = meas[k0, 1:]
    return q0, goals, meas


def latencies(plant):
    out = []
    for seed in SEEDS:
        sw = read_swing(plant, seed)
        for at in BLOCK_AT:
            d = detection(*blocked(sw, at))
            out.append(None if d is None else d - at)
    return out


def test_the_band_holds_the_femur_far_off_its_model_the_way_no_contact_turns_it():
    """The case the decision must handle: the free descent's femur channel 30-90 mrad on the
    non-contact side (the contact benchmark's rubber(f) after a change: 40-70)."""
    est = FreeRunEstimator(MODEL, adapt=False)
    for plant in BANDS.values():
        q0, goals, meas = read_swing(plant, 40)
        est.start_swing(0, q0, goals[0])
        d = []
        for k in range(len(goals)):
            e = est.update(0, goals[k], meas[k], k >= ASCENT)
            if k >= ASCENT + 10:
                d.append(lever_signed(e.error, e.expected, est._lf, est._a_f, est._a_t)[1])
        assert -0.09 < max(d) < -0.03, max(d)


@pytest.mark.parametrize("name", sorted(BANDS))
def test_a_femur_band_after_a_change_is_found_within_the_latency_budget(name):
    lat = latencies(BANDS[name])
    assert all(v is not None and 0 <= v <= LATENCY_BUDGET for v in lat), lat


@pytest.mark.parametrize("name", sorted(BANDS))
def test_the_free_descents_of_a_banded_leg_raise_no_alarm(name):
    hits = [seed for seed in SEEDS if detection(*read_swing(BANDS[name], seed)) is not None]
    assert not hits


def test_without_the_baseline_the_same_touchdowns_are_late(monkeypatch):
    """What the baseline buys: measured from 0, the touchdown must first undo the band's lead."""
    monkeypatch.setattr(oe, "MISFIT_RATE", None)
    lat = latencies(BANDS["pull"])
    assert np.median([v for v in lat if v is not None]) > LATENCY_BUDGET, lat


def test_a_leg_its_model_fits_decides_as_without_the_baseline(monkeypatch):
    cases = []
    for seed in SEEDS:
        sw = read_swing(TRAINED, seed)
        cases += [sw] + [blocked(sw, at) for at in BLOCK_AT]
    with_baseline = [detection(*sw) for sw in cases]
    monkeypatch.setattr(oe, "MISFIT_RATE", None)
    assert with_baseline == [detection(*sw) for sw in cases]
    assert with_baseline[0] is None and all(d is not None for d in with_baseline[1:4])


def test_a_one_tick_dip_does_not_move_the_baseline():
    """The baseline follows the median of the last three samples: a reading spike the non-contact
    way, then back, leaves it where it was, so the return is not read as a touchdown."""
    from estimator.oe import _LegState
    from estimator.oe_decision import misfit_step

    st = _LegState([0.0, 0.0, 0.0])
    rate = 0.002
    out = [misfit_step(st, 1, x, rate) for x in (-0.05, -0.05, -0.05, -0.25, -0.05, -0.05)]
    assert out[3] < -0.1  # the dip itself reads far the non-contact way
    assert abs(out[4]) < 1e-12 and abs(out[5]) < 1e-12  # back on the band's misfit: 0


# --- a noisy potentiometer (the worn-sensor reality): the drift widens, the band's return does not

NOISE_TICKS = 0.4  # reading noise before the 10-bit ADC, in AX-12 ticks (worn-sensor#0: 0.37)


def read_noisy(plant, seed):
    q0, goals, meas = swing(plant, seed, noise=NOISE_TICKS * RAD_PER_TICK)
    return q0, goals, read(meas)


NOISY = calibrated_model(swing_of=read_noisy)


def soft_press(plant, seed, at, keep=0.5):
    """A swing of `plant` whose foot meets soft ground at descent tick `at`: from there femur and
    tibia keep `keep` of their free motion per tick, read with noise in whole ticks."""
    q0, goals, truth = swing(plant, seed, noise=0.0)
    k0 = ASCENT + at
    for k in range(len(truth) - 1, k0, -1):  # per-tick motion from k0 on, scaled
        truth[k, 1:] -= truth[k - 1, 1:]
    truth[k0 + 1:, 1:] *= keep
    truth[k0:, 1:] = np.cumsum(truth[k0:, 1:], axis=0)
    noise = np.random.default_rng(seed + 777).normal(0.0, NOISE_TICKS * RAD_PER_TICK, truth.shape)
    return q0, goals, read(truth + noise)


def noisy_detection(sw):
    est = FreeRunEstimator(NOISY, adapt=False)
    q0, goals, meas = sw
    est.start_swing(0, q0, goals[0])
    for k in range(len(goals)):
        if est.update(0, goals[k], meas[k], k >= ASCENT).contact:
            return k - ASCENT
    return None


def test_a_noisy_reading_widens_the_drift_beyond_half_a_tick_a_tick():
    """The case: levels set on noisy readings, so MISFIT_RATE x drift exceeds the cap."""
    assert (oe.MISFIT_RATE * NOISY.calibration.drift[1:] > oe.MISFIT_RATE_MAX).all()


def test_a_soft_touchdown_of_a_banded_leg_read_by_a_noisy_sensor_is_found_within_three_ticks():
    """The baseline comes back at most half a reading tick a tick: a noisy sensor's wider drift
    does not let it eat the slow push of a soft touchdown (uncapped: 4 ticks on 2 of 18 here)."""
    lat = []
    for seed in SEEDS:
        for at in BLOCK_AT:
            d = noisy_detection(soft_press(BANDS["pull"], seed, at))
            lat.append(None if d is None else d - at)
    assert all(v is not None and 0 <= v <= 3 for v in lat), lat


@pytest.mark.parametrize("name", sorted(BANDS))
def test_the_free_descents_of_a_banded_leg_read_by_a_noisy_sensor_raise_no_alarm(name):
    hits = [seed for seed in SEEDS if noisy_detection(read_noisy(BANDS[name], seed)) is not None]
    assert not hits
