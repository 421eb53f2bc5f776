"""The oe estimator's continuous mode: any motion, no swing boundaries, a contact held until the
leg is free again (estimator/oe.py `update_continuous`), on T1-T6-style trials made in our world:
the foot circle run three times without a stop through an obstacle, oe trained on free motion
only."""
from __future__ import annotations

import pytest

from estimator.oe import BACK, FreeRunEstimator
from lab.experiments.continuous_trials import TRIALS, collect_trial
from lab.experiments.replay import contact_events, episodes, free_rows_flagged, replay, runs

TRIAL = {t.name: t for t in TRIALS}


@pytest.fixture(scope="module")
def model():
    from gait.robot import load_robot
    from lab.datasets import DatasetSpec, collect
    from lab.training.freerun_fit import train_free_run

    log = collect(DatasetSpec("free-3mm", targets=400, interp="3mm", seed=1))
    return train_free_run(log, load_robot(), leg="LF")


@pytest.fixture(scope="module")
def logs():
    return {name: collect_trial(TRIAL[name]) for name in ("T1", "T3", "T5")}


def continuous(model, log):
    return replay(FreeRunEstimator(model, adapt=False, continuous=True), log, "LF")


def test_free_circle_is_clean(model, logs):
    assert not continuous(model, logs["T1"]).flag.any()


def test_each_contact_found_and_released_after_lift_off(model, logs):
    log = logs["T3"]
    flag = continuous(model, log).flag
    eps = episodes(flag, log.contact)
    assert len(eps) == 3  # one per circle
    for ep in eps:
        assert ep["latency"] is not None and ep["latency"] <= 3
        assert ep["release"] is not None and ep["release"] <= 3  # off within 3 rows of lift-off
    # between the episodes the flag is down: each flag run lies on one episode (and its release)
    events = contact_events(log.contact)
    assert len(runs(flag)) == len(events)
    assert free_rows_flagged(flag, log.contact)["fraction"] <= 0.05


def test_a_second_contact_is_found_after_a_release(model, logs):
    log = logs["T3"]
    est = FreeRunEstimator(model, adapt=False, continuous=True)
    flag = replay(est, log, "LF").flag
    (s1, e1), (s2, _), _ = contact_events(log.contact)
    assert flag[s1 : s1 + 4].any()
    assert not flag[e1 + 4 : s2].any()  # released, and quiet until the next circle meets the plate
    assert flag[s2 : s2 + 4].any()
    assert est.episodes(0) == 3


def test_femur_bar_is_found_counted_against_the_foot_lever(model, logs):
    """A bar above the femur, met as it rises, turns the femur the way no push of the ground on
    the foot does: the other-way channel finds it."""
    log = logs["T5"]
    eps = episodes(continuous(model, log).flag, log.contact)
    assert len(eps) == 3 and all(ep["latency"] is not None and ep["latency"] <= 3 for ep in eps)
    # the contact-way channels alone (the gait's rule) do not see the first bar
    est = FreeRunEstimator(model, adapt=False, continuous=True)
    est.both_ways = False
    s, e = contact_events(log.contact)[0]
    r = replay(est, log, "LF")
    assert not r.flag[s : e + 1].any()


def test_swing_mode_keeps_the_gait_behaviour(model, logs):
    """Without the continuous mode (the gait's), a detection is final for the segment: nothing
    releases, the flag stays on long after lift-off."""
    log = logs["T3"]
    swing = replay(FreeRunEstimator(model, adapt=False), log, "LF").flag
    cont = continuous(model, log).flag
    assert free_rows_flagged(swing, log.contact)["flagged"] > free_rows_flagged(cont, log.contact)["flagged"]


def test_continuous_update_keeps_no_record(model, logs):
    """Per tick: no buffer that grows (the adaptation's swing record stays off)."""
    log = logs["T3"]
    est = FreeRunEstimator(model, adapt=True, continuous=True)
    replay(est, log, "LF")
    st = est._legs[0]
    assert st.goals is None and st.meas is None
    assert len(st.cusum) == BACK + 3


def test_every_leg_the_same(model):
    """A model of LF on the trial run by another leg (its own leg frame): the same episodes."""
    from gait.robot import LEG_NAMES

    log = collect_trial(TRIAL["T3"], leg="RM")
    flag = replay(FreeRunEstimator(model, adapt=False, continuous=True), log, "RM").flag
    eps = episodes(flag, log.contact)
    assert "RM" in LEG_NAMES and len(eps) == 3
    assert all(ep["latency"] is not None and ep["latency"] <= 3 for ep in eps)
    assert free_rows_flagged(flag, log.contact)["fraction"] <= 0.05
