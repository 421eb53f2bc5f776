"""Spikes in a log (issue 15 item 8): found by the log's own statistics, left out of the gap
and the fit (masked and counted, not silently interpolated), reported per joint and per log.
Single-sample position spikes (the STS servo line's -pi glitch) once nearly doubled the
reported gap with no warning."""
from __future__ import annotations

import numpy as np
import pytest

from gap_synth import bench_log, bench_plant, site_of
from lab.gap.diagnose import diagnose, gap_of
from lab.gap.fit import residuals, valid_mask
from lab.gap.outliers import find_spikes, masked_segments, repaired, spikes_1d
from lab.gap.report import write_report
from lab.gap.segments import make_segments, split
from lab.logio import JointLog

Q = 2 * np.pi / 4096  # a 12-bit encoder's quantum


def _quantised(x, q=Q):
    return np.round(x / q) * q


def _motion(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    return _quantised(0.6 * np.sin(1.7 * t) + 0.3 * np.sin(4.1 * t + 1) + 0.002 * rng.normal(size=n))


def test_one_and_two_sample_spikes_are_found_where_they_are():
    x = _motion()
    spiky = x.copy()
    singles, pair = [17, 400, 1201, 2999], [2000, 2001]
    spiky[singles] = [-np.pi, np.pi, x[1201] + 0.05, -np.pi]  # the last sample too
    spiky[pair] = x[1999] + 0.3
    assert not spikes_1d(x, Q).any()
    assert np.flatnonzero(spikes_1d(spiky, Q)).tolist() == sorted(singles + pair)


@pytest.mark.parametrize("name", ["still", "noise", "steps", "limit_cycle", "hard_stop", "fast_sine"])
def test_real_motion_is_no_spike(name):
    """What curves as sharply as a small spike, but with the motion around it as large: the
    tip of a loose joint's limit cycle, a stop hit at speed, steps; and reading noise."""
    n = 1000
    k = np.arange(n)
    rng = np.random.default_rng(1)
    x = {"still": np.zeros(n),
         "noise": _quantised(0.004 * rng.normal(size=n)),  # +-3 quanta of reading noise
         "steps": _quantised(np.where((k // 60) % 2, 0.4, -0.2) + 0.001 * rng.normal(size=n)),
         "limit_cycle": _quantised(0.02 * np.abs((k % 20) - 10)),  # 0.2 rad peak to peak, V-shaped tips
         "hard_stop": _quantised(np.minimum(0.03 * (k % 100), 1.2) + np.where(k % 100 == 41, -0.02, 0.0)),
         "fast_sine": _quantised(1.0 * np.sin(2 * np.pi * 8 * k * 0.005))}[name]
    assert not spikes_1d(x, Q).any()


def test_the_threshold_follows_the_log_not_a_number_of_radians():
    """Scaled by 1000 (signal, spikes and quantum), the same samples are flagged: the test is
    relative to the log's own motion and resolution."""
    x = _motion(seed=3)
    x[[100, 900]] += [0.05, -0.08]
    assert (spikes_1d(x, Q) == spikes_1d(1000 * x, 1000 * Q)).all()
    assert spikes_1d(x, Q)[[100, 900]].all()


def test_a_jump_across_a_time_gap_is_no_spike_and_the_mask_marks_only_readings():
    n = 600
    t = np.arange(n) * 0.005
    t[300:] += 1.0  # the log pauses
    q = np.r_[np.zeros(300), np.full(300, 0.5)][:, None]  # and resumes elsewhere
    meas = q.copy()
    meas[150, 0] = -np.pi
    log = JointLog({"period": "0.005", "source": "t"}, t, None, ("arm",), q, meas)
    mask = find_spikes(log, Q)
    assert np.flatnonzero(mask[:, 0]).tolist() == [150]
    fixed = repaired(log, mask)
    assert fixed.set is log.set and fixed.meas[150, 0] == 0.0 and log.meas[150, 0] == -np.pi
    segs = masked_segments(make_segments(fixed, 100), mask)
    valid = valid_mask(segs)
    assert valid is not None and (~valid).sum() == 1
    r = residuals([s.meas + 1.0 for s in segs], segs)  # every reading off by 1 rad, except the spike
    assert r[~valid].tolist() == [0.0] and (r[valid] == 1.0).all()
    assert gap_of(r, ("arm",), 0.0, valid)["total"] == pytest.approx(1.0)


def test_spikes_are_left_out_of_the_gap_and_the_fit_counted_and_reported(tmp_path):
    plant = bench_plant()
    target = bench_log(plant, effects=[(site_of(plant, "gain:arm"), [1.3])], seed=2)
    reference = bench_log(plant, seed=7)
    clean = diagnose(plant, target, reference).result

    def spiked(log, rows):
        meas = log.meas.copy()
        meas[rows, 0] = -np.pi
        return JointLog(dict(log.meta), log.t, None, log.joints, log.set, meas)

    t_rows, r_rows = [40, 333, 901, 1500, 1777, 2210], [100, 1400]
    spiky_target, spiky_ref = spiked(target, t_rows), spiked(reference, r_rows)
    # unmasked, the spikes would more than double the held-out gap of the nominal plant
    held = split(make_segments(spiky_target))[1]
    naive = np.sqrt(np.mean(residuals(plant.simulate(held, {}, []), held) ** 2))
    held = split(make_segments(target))[1]
    plain = np.sqrt(np.mean(residuals(plant.simulate(held, {}, []), held) ** 2))
    assert naive > 2 * plain

    d = diagnose(plant, spiky_target, spiky_ref, target_name="T", reference_name="R")
    r = d.result
    assert r["outliers"]["target"]["per_joint"] == {"arm": len(t_rows)}
    assert r["outliers"]["reference"]["per_joint"] == {"arm": len(r_rows)}
    assert r["outliers"]["target"]["t"] == pytest.approx([float(target.t[k]) for k in t_rows])
    assert r["gap_before"]["total"] == pytest.approx(clean["gap_before"]["total"], rel=0.03)
    assert r["calibration"]["reference_gap"]["total"] == pytest.approx(clean["calibration"]["reference_gap"]["total"],
                                                                       rel=0.1, abs=2e-4)
    assert [e["effect"] for e in r["verdict"]["effects"]] == [e["effect"] for e in clean["verdict"]["effects"]] == ["gain"]
    assert r["verdict"]["status"] == "named_with_warnings"  # the spikes are a warning
    assert any(w.startswith("T: 6 spike reading(s) (meas_arm 6)") and "left out of the gap and the fit" in w
               for w in r["warnings"])
    assert any(w.startswith("R: 2 spike reading(s)") for w in r["warnings"])
    write_report(d, tmp_path / "rep", plant.joints, plant.period)
    assert "T: 6 spike reading(s)" in (tmp_path / "rep" / "report.md").read_text()
