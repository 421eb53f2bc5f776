"""`scarab bench controller`: a recorded walk replayed through the daemon's controller, the JSON
it writes and where it says the time goes. Behaviour only: no timing is asserted."""
import json

import pytest

import numpy as np

from lab.bench.controller import PHASES, TICK_KINDS, PhaseClock, least_per_tick, record_walk, replay

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def recording():
    return record_walk(2.0, terrain="rough", seed=1)


def test_the_bench_writes_its_json_with_every_phase(scarab, tmp_path):
    out = tmp_path / "controller.json"
    assert scarab("bench", "controller", "--seconds", "2", "--repeat", "2", "--json", out) == 0
    r = json.loads(out.read_text())
    assert r["schema"] == "scarab-bench-controller/1"
    assert r["ticks"] == 200 and r["recording"]["walk_ticks"] == 200 and r["replays"] == 2
    assert r["recording"]["terrain"] == "rough" and r["estimator"] == "recommended"
    for key in ("tick_us", "control_cpu_us", "frame_cpu_us"):
        assert set(r[key]) >= {"p50", "p99", "max"}
    assert set(r["verdict"]) == {"p99_ok", "max_ok"}
    assert len(r["replay_runs"]) == 2
    for run in r["replay_runs"]:  # each replay as measured: never below the least over them
        assert run["tick_cpu_us"]["max"] >= r["tick_us"]["max"] and run["tick_wall_us"]["p50"] > 0
    assert set(r["phases_us"]) == set(PHASES)
    assert sum(p["share"] for p in r["phases_us"].values()) == pytest.approx(1.0)
    # two seconds hold a whole tripod frame: swings, a landing, a body phase and the next frame
    for phase in PHASES:
        assert r["phases_us"][phase]["ticks"] > 0, phase
    assert set(r["kinds"]) == set(TICK_KINDS)
    assert r["kinds"]["swing"]["share"] > r["kinds"]["body"]["share"] > r["kinds"]["landing"]["share"] > 0
    assert r["slowest"] and {s["kind"] for s in r["slowest"]} <= set(TICK_KINDS)
    assert r["host"]["python"] and r["host"]["numpy"] and len(r["load"]["before"]) == 3


def test_a_replay_is_the_recording_s_walk(recording):
    """Open loop on the recorded positions, the daemon's controller still walks it: it swings and
    lands, and every walking tick is timed."""
    t = replay(recording)
    assert len(t.control_cpu) == recording.walk_ticks == 200
    assert (t.control_cpu > 0).all() and (t.frame_cpu > 0).all()
    assert t.swings >= 3
    assert {TICK_KINDS[k] for k in t.kind} == set(TICK_KINDS)


def test_the_paced_instrumented_replay_times_each_tick_by_phase(recording):
    t = replay(recording.head(60), pace=True, instrumented=True)
    assert t.phases.shape == (60, len(PHASES))
    assert (t.phases.sum(axis=1) > 0).all()


def test_a_bad_estimator_is_one_line_and_exit_2(scarab, error_line, tmp_path):
    out = tmp_path / "controller.json"
    assert scarab("bench", "controller", "--estimator", "nope", "--json", out) == 2
    assert "--estimator" in error_line()
    assert not out.exists()


def test_the_phase_clock_counts_each_phase_without_the_phases_inside_it():
    now = [0]
    clock = PhaseClock(("outer", "inner"), clock=lambda: now[0])

    def inner():
        now[0] += 5

    def outer():
        now[0] += 3
        timed_inner()
        now[0] += 2

    timed_inner = clock.wrap("inner", inner)
    clock.wrap("outer", outer)()
    assert clock.take() == [5, 5]
    assert clock.take() == [0, 0]


def test_each_tick_s_least_is_taken_over_the_replays_matching_ticks_by_kind_and_order():
    """The second replay landed a tick later: its landing is matched with the first's (ticks of a
    kind one replay has more of are left out)."""
    first, second = np.array([5, 9, 7, 3]), np.array([4, 3, 8, 2])
    kinds = [np.array([0, 2, 1, 1]), np.array([0, 0, 2, 1])]
    least, kind, tick = least_per_tick([first, second], kinds)
    assert least.tolist() == [4, 8, 2] and kind.tolist() == [0, 2, 1] and tick.tolist() == [0, 1, 2]
    phases, _, _ = least_per_tick([np.ones((4, 2)), np.zeros((4, 2))], kinds)
    assert phases.shape == (3, 2) and not phases.any()
