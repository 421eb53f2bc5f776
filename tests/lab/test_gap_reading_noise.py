"""The reading's own noise (issue 15, item 1: the encoder's resolution and noise): measured on
the reference where a joint rests, and taken out of every gap as the quantisation is, so a
noisy sensor's floor is not read as an effect's share, and a noiseless one's gap is unchanged."""
from __future__ import annotations

import numpy as np
import pytest

from gap_synth import bench_log, bench_plant, site_of
from lab.gap.diagnose import diagnose, gap_of
from lab.gap.reading_noise import MIN_REST_ROWS, SETTLE_ROWS, reading_noise
from lab.logio import JointLog

Q = 0.005  # rad per tick


def _log(set_, true, noise=0.0, seed=0) -> JointLog:
    """One joint: a reading of `true` with Gaussian noise, quantised to Q."""
    n = len(set_)
    y = true + np.random.default_rng(seed).normal(0.0, noise, n) if noise else true
    return JointLog({"period": "0.01", "source": "test"}, np.arange(n) * 0.01, None, ("arm",),
                    np.asarray(set_, float)[:, None], (np.round(y / Q) * Q)[:, None])


def _rests(n_rests=60, rest=60, seed=1):
    """Set-points held for `rest` rows each; the shaft settles onto each with a decaying ring
    (crossing ticks while it settles) and then rests between ticks."""
    rng = np.random.default_rng(seed)
    goals = rng.uniform(-0.5, 0.5, n_rests)
    k = np.arange(rest)
    set_ = np.repeat(goals, rest)
    prev = np.r_[goals[0], goals[:-1]]
    true = np.concatenate([g + (p - g) * np.exp(-k / 1.2) * np.cos(k) for g, p in zip(goals, prev)])
    return set_, true


@pytest.mark.parametrize("sigma_ticks", [0.3, 0.5, 1.0])
def test_a_noisy_readings_noise_is_measured_where_the_joint_rests(sigma_ticks):
    set_, true = _rests()
    rec = reading_noise(_log(set_, true, noise=sigma_ticks * Q), Q)
    assert rec["rest_rows"]["arm"] >= MIN_REST_ROWS
    assert rec["per_joint"]["arm"] == pytest.approx(sigma_ticks * Q, rel=0.2)


def test_a_noiseless_reading_has_none_though_the_shaft_settles_and_sits_on_a_tick_edge():
    set_, true = _rests()
    assert reading_noise(_log(set_, true), Q)["per_joint"]["arm"] == 0.0
    # a shaft resting a hair from a tick edge, with a tick's flicker on a few rows, is no noise either
    edge = np.full(len(set_), 0.5 * Q + 1e-6)
    edge[::17] -= 2e-6
    assert reading_noise(_log(np.zeros(len(set_)), edge), Q)["per_joint"]["arm"] == 0.0


def test_spikes_are_left_out_and_too_few_rest_rows_give_no_estimate():
    set_, true = _rests()
    log = _log(set_, true)
    meas = log.meas.copy()
    meas[SETTLE_ROWS + 20::97, 0] += 0.5  # single-sample spikes at rest
    mask = np.zeros(meas.shape, dtype=bool)
    mask[SETTLE_ROWS + 20::97, 0] = True
    spiky = JointLog(log.meta, log.t, None, log.joints, log.set, meas)
    assert reading_noise(spiky, Q)["per_joint"]["arm"] > 0.01  # unmasked, they read as noise
    assert reading_noise(spiky, Q, mask)["per_joint"]["arm"] == 0.0
    moving = np.sin(np.arange(3000) * 0.01)  # never at rest
    assert reading_noise(_log(moving, moving, noise=Q), Q)["per_joint"]["arm"] is None


def test_a_gap_takes_the_noise_out_as_it_takes_the_quantisation():
    rng = np.random.default_rng(3)
    r = rng.normal(0.0, 0.004, (20000, 1))
    rec = {"per_joint": {"arm": 0.004}}
    assert gap_of(r, ("arm",), 0.0)["total"] == pytest.approx(0.004, rel=0.02)
    assert gap_of(r, ("arm",), 0.0, noise=rec)["total"] < 0.0005
    assert gap_of(r, ("arm",), 0.0, noise={"per_joint": {"arm": None}})["total"] == pytest.approx(0.004, rel=0.02)


def _bench_steps(plant, n, seed, noise, effects=()):
    """The bench plant's own run over smoothed steps held 3 s each (the pendulum has settled
    for most of each hold), read through an encoder with Gaussian noise."""
    rng = np.random.default_rng(seed)
    hold = int(round(3.0 / plant.period))
    levels = np.repeat(rng.uniform(-0.8, 0.8, -(-n // hold)), hold)[:n]
    goal = np.convolve(np.r_[np.full(7, levels[0]), levels, np.full(7, levels[-1])], np.ones(15) / 15, mode="valid")
    return bench_log(plant, effects=effects, goal=goal, sensor=lambda y: y + rng.normal(0.0, noise, len(y)))


def test_the_diagnosis_measures_the_references_noise_and_its_gaps_discount_it():
    """A bench whose encoder reads with 0.6 tick of noise: the reference's noise is found, its
    floor is the plant's error and not the sensor's, and a gain change is named with the shrink
    it has above that noise; a bench that never rests (noise unknown) is diagnosed as
    before, nothing discounted."""
    plant = bench_plant()
    sigma = 0.6 * plant.resolution
    ref = _bench_steps(plant, 3600, 6, sigma)
    target = _bench_steps(plant, 3600, 7, sigma, effects=[(site_of(plant, "gain:arm"), [1.4])])
    r = diagnose(plant, target, ref).result
    found = r["calibration"]["reading_noise"]["per_joint"]["arm"]
    assert found == pytest.approx(sigma, rel=0.25)
    # the floor is the plant's own error (here: replays started from noisy readings), not the noise
    plain = r["calibration"]["ladder"]["floor_gap_rad"]  # the quantisation alone taken out
    assert r["calibration"]["reference_gap"]["total"] < 0.8 * plain
    assert [f"{e['effect']}:{e['site']}" for e in r["verdict"]["effects"]] == ["gain:arm"]
    assert r["verdict"]["shrink"] >= 0.65

    swinging = bench_log(plant, n=3600, seed=6)  # its holds ring: no rest to measure on
    assert diagnose(plant, swinging, swinging).result["calibration"]["reading_noise"]["per_joint"]["arm"] in (None, 0.0)
