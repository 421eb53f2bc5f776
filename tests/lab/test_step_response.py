"""measure_step (lab.gap.step_response): one measurement for a real recording and a model.
Checked on analytic responses whose overshoot, peak time and rise are known."""
from __future__ import annotations

import math

import numpy as np
import pytest

from lab.gap.step_response import StepResponseError, first_order_rise, measure_step

ZETA, WN, A, T0 = 0.70, 13.0, 500.0, 0.40  # damping ratio, rad/s, step, s


def second_order(t, zeta=ZETA, wn=WN, a=A, t0=T0):
    u = np.maximum(np.asarray(t, dtype=float) - t0, 0.0)
    wd = wn * math.sqrt(1 - zeta ** 2)
    return a * (1 - np.exp(-zeta * wn * u) * (np.cos(wd * u) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * u)))


def known(zeta=ZETA, wn=WN):
    """(overshoot %, peak time s, 10-90 % rise s) of the analytic response."""
    wd = wn * math.sqrt(1 - zeta ** 2)
    fine = np.arange(0, 2.0, 1e-5)
    y = second_order(fine + T0, zeta, wn) / A
    rise = fine[np.argmax(y >= 0.9)] - fine[np.argmax(y >= 0.1)]
    return 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), math.pi / wd, rise


def test_a_second_order_step_at_1_khz_measures_its_known_overshoot_peak_and_rise():
    t = np.arange(0, 2.5, 0.001)
    r = measure_step(t, second_order(t))
    overshoot, peak, rise = known()
    assert overshoot == pytest.approx(4.6, abs=0.1)  # the chosen damping gives ~4.6 %
    assert r.overshoot_pct == pytest.approx(overshoot, abs=0.01)
    assert r.motion_start == pytest.approx(T0, abs=0.002)
    assert r.peak_time == pytest.approx(peak, abs=0.002)
    assert r.rise_10_90 == pytest.approx(rise, abs=0.0005)
    assert (r.initial, r.settled, r.step) == (0.0, pytest.approx(A, abs=1e-3), pytest.approx(A, abs=1e-3))
    assert r.departure == pytest.approx(0.0, abs=0.002)  # the trace leaves at once on a 1 ms grid
    assert r.trough_time > r.peak_time and r.undershoot_pct < 0.5


def test_a_jittered_60_hz_quantised_sampling_of_it_measures_the_same_within_its_resolution():
    rng = np.random.default_rng(3)
    overshoot, peak, rise = known()
    errors = []
    for trial in range(20):
        true_t = np.cumsum(rng.uniform(0.014, 0.026, 200))  # ~50-70 Hz, random phase
        stamped = np.round((true_t + rng.normal(0, 0.003, 200)) / 0.001) * 0.001  # host stamps jitter
        stamped = np.maximum.accumulate(stamped + np.arange(200) * 1e-9)
        x = np.floor(second_order(true_t) + 0.5)  # integer ticks
        r = measure_step(stamped, x)
        errors.append((r.overshoot_pct - overshoot, r.peak_time - peak, r.rise_10_90 - rise))
    e = np.abs(np.array(errors))
    assert e[:, 0].max() < 0.45  # a tick of quantisation is 0.2 % of the step
    # the start fit is good to a few ms; a broad peak's plateau at 60 Hz to about 20 ms at worst
    assert e[:, 1].max() < 0.025 and np.median(e[:, 1]) < 0.008
    assert e[:, 2].max() < 0.012


def test_the_start_fit_recovers_a_first_order_speed_up():
    t = np.arange(0, 3.0, 0.001)
    y = np.minimum(first_order_rise(t, 0.5, 0.04, 1300.0), 498.0)
    r = measure_step(t, y)
    assert r.motion_start == pytest.approx(0.5, abs=0.001)
    assert r.start_tau == pytest.approx(0.04, rel=0.05)
    assert r.slew == pytest.approx(1300.0, rel=0.01)
    assert r.overshoot_pct == pytest.approx(0.0, abs=1e-9)


def test_a_downward_step_and_a_rest_that_flickers():
    t = np.arange(0, 2.5, 0.016)
    x = 800 - np.floor(second_order(t) + 0.5)
    x[[3, 8, 12, 19]] += 1  # a tick of flicker at rest
    r = measure_step(t, x)
    overshoot, peak, _ = known()
    assert r.step == pytest.approx(-A, abs=1) and r.rest_band == 1.0
    assert r.overshoot_pct == pytest.approx(overshoot, abs=0.45)
    assert r.peak_time == pytest.approx(peak, abs=0.02)


def test_the_measurement_sees_a_slower_response_as_slower():
    """It can fail: a response with less damping must read more overshoot and later peaks."""
    t = np.arange(0, 2.5, 0.001)
    stiff, soft = measure_step(t, second_order(t, 0.7, 13.0)), measure_step(t, second_order(t, 0.6, 10.0))
    assert soft.overshoot_pct > stiff.overshoot_pct + 3
    assert soft.peak_time > stiff.peak_time + 0.05


@pytest.mark.parametrize("t,x,message", [
    (np.arange(4) * 0.1, np.arange(4.0), "too few"),
    (np.arange(100) * 0.01, np.full(100, 3.0), "does not move"),
    (np.arange(100) * 0.01, np.arange(100.0), "no rest before the motion"),
    (np.arange(100) * 0.01, np.where(np.arange(100) < 50, 0.0, 100.0), "no settled part"),
    (np.r_[0.0, 0.0, np.arange(2, 100) * 0.01], np.zeros(100), "do not increase"),
])
def test_a_trace_without_a_step_is_refused(t, x, message):
    with pytest.raises(StepResponseError, match=message):
        measure_step(t, x)
