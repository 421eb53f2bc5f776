"""The oe's levels along the descent (`oe_decision.level_profiles`): a free descent's re-anchor
transient sets the levels of its first ticks only, so a touchdown later in the descent is found
against what free descents did there; model files keep them and refuse bad ones."""
import numpy as np
import pytest

from estimator.freerun import step
from estimator.model_store import ModelFormatError
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.oe_decision import H_MIN, H_SAFETY, Calibration, calibrate, directional, level_profiles
from test_oe_fast_path import GRAV, PARAMS  # a known leg: the plant is the model
TRANSIENT = np.array([0.0, 3.0, 7.5, 12.0, 15.0, 13.5, 10.5, 6.0, 3.0, 0.75]) * 1e-3  # rad, femur lags


def free_descents(n=30, seed=0):
    """Residuals (expected - measured) and touchdown directions of free descents 50-90 ticks
    long: a transient on the femur in the first ten ticks (the measured femur above the model,
    the contact's way), up to 15 mrad on one descent in six and a fifth of that on the others,
    then half a reading tick of noise."""
    rng = np.random.default_rng(seed)
    res, dirs = [], []
    for i in range(n):
        k = int(rng.integers(50, 90))
        r = rng.uniform(-1.0, 1.0, (k, 3)) * 2.5e-3
        r[:10, 1] -= TRANSIENT * (1.0 if i % 6 == 0 else 0.2)
        res.append(r)
        dirs.append(np.ones((k, 3)))
    return res, dirs


def test_levels_fall_after_the_transient_and_bound_every_free_descent_at_every_tick():
    res, dirs = free_descents()
    cal = calibrate(res, dirs, by_tick=True)
    h, r_max = cal.h_by_tick, cal.r_max_by_tick
    assert np.allclose(h[0], cal.cusum_h) and np.allclose(r_max[0], cal.r_max)  # row 0: the single levels
    assert (np.diff(h, axis=0) <= 0).all() and (np.diff(r_max, axis=0) <= 0).all()  # never rise
    assert cal.cusum_h[1] > 2 * H_MIN  # the transient sets the femur's single h ...
    assert h[20, 1] == pytest.approx(H_MIN)  # ... and not the levels past it
    assert r_max[20, 1] < 0.5 * cal.r_max[1]
    for r, s in zip(res, dirs):  # every free descent within them by the margins, tick by tick
        d = directional(r, s)
        cusum = np.zeros(3)
        for k in range(len(d)):
            row = min(k, len(h) - 1)
            cusum = np.maximum(0.0, cusum + d[k] - cal.drift)
            assert (H_SAFETY * cusum <= h[row] + 1e-12).all()
            assert (np.abs(r[k]) < r_max[row]).all()


def test_the_last_row_holds_what_the_long_descents_did_past_the_median_length():
    res, dirs = free_descents()
    res[0] = np.vstack([res[0], np.full((40, 3), 6e-3)])  # one long descent, large at its end
    dirs[0] = np.ones((len(res[0]), 3))
    h, r_max = level_profiles([directional(r, s) for r, s in zip(res, dirs)], res,
                              calibrate(res, dirs).drift)
    assert len(h) == int(np.median([len(r) for r in res]))
    assert r_max[-1, 1] >= 1.3 * 6e-3 - 1e-12  # its end is past the last row: counted there


def _descent(model, blocked_at=None, transient=True, ticks=70):
    """Free-run a swing whose descent starts at once: the plant is the model's own parameters,
    the measured femur lags by TRANSIENT in the descent's first ticks and, from `blocked_at` on,
    stays where it was (the ground holds the foot). Returns the first tick flagged, or None."""
    est = FreeRunEstimator(model, adapt=False)
    goals = np.linspace([0.0, 0.3, -0.2], [0.0, -0.4, 0.3], ticks)
    th, w = goals[0].copy(), np.zeros(3)
    est.start_swing(0, th, goals[0])
    held = None
    for k in range(ticks):
        th, w, _ = step(th, w, goals[k], PARAMS, GRAV)
        meas = th.copy()
        if transient and k < len(TRANSIENT):
            meas[1] += TRANSIENT[k]
        if blocked_at is not None and k >= blocked_at:
            held = meas[1] if held is None else held
            meas[1] = held
        if est.update(0, goals[k], meas, checking=True).contact:
            return k
    return None


def test_a_touchdown_late_in_the_descent_is_found_sooner_with_levels_by_tick_and_the_transient_stays_free():
    res, dirs = free_descents()
    by_tick = FreeRunModel(PARAMS, GRAV, calibrate(res, dirs, by_tick=True))
    single = FreeRunModel(PARAMS, GRAV, calibrate(res, dirs, by_tick=False))
    for model in (by_tick, single):
        assert _descent(model) is None  # the free descent, transient included, raises no alarm
    late = {name: _descent(m, blocked_at=45) - 45 for name, m in (("by tick", by_tick), ("single", single))}
    assert late["by tick"] < late["single"], late
    assert late["by tick"] <= 3, late


def test_model_files_keep_the_levels_by_tick_and_refuse_bad_ones(tmp_path):
    res, dirs = free_descents()
    cal = calibrate(res, dirs, by_tick=True)
    path = tmp_path / "lf.oe"
    FreeRunModel(PARAMS, GRAV, cal).save(path)
    back = FreeRunModel.load(path).calibration
    assert np.array_equal(back.h_by_tick, cal.h_by_tick) and np.array_equal(back.r_max_by_tick, cal.r_max_by_tick)
    old = tmp_path / "single.oe"  # a file from before: the same levels on every tick
    FreeRunModel(PARAMS, GRAV, calibrate(res, dirs)).save(old)
    assert FreeRunModel.load(old).calibration.h_by_tick is None
    for bad, match in ((Calibration(cal.drift, cal.cusum_h, cal.r_max, cal.checked, -cal.h_by_tick, cal.r_max_by_tick),
                        "finite and positive"),
                       (Calibration(cal.drift, cal.cusum_h, cal.r_max, cal.checked, cal.h_by_tick[:5], cal.r_max_by_tick),
                        "as many for h as for r_max")):
        p = tmp_path / "bad.oe"
        FreeRunModel(PARAMS, GRAV, bad).save(p)
        with pytest.raises(ModelFormatError, match=match):
            FreeRunModel.load(p)
