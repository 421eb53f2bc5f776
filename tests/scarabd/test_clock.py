"""The control thread's clock: deadline arithmetic, the absolute sleep, real-time setup, stats
and the hand-off primitives. No timing asserts: timing is measured by `scarab bench loop`."""
from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from scarabd.clock import PERIOD_NS, DeadlineSleeper, make_realtime, next_deadline, share_fifo
from scarabd.loop import LoopStats
from scarabd.telemetry import EventQueue, Mailbox, distribution


def test_next_deadline_on_time_and_after_an_overrun():
    assert next_deadline(1000, 1500, 1000) == (2000, 0)
    assert next_deadline(1000, 1999, 1000) == (2000, 0)
    assert next_deadline(1000, 2000, 1000) == (3000, 1)  # reaching the next deadline misses it
    assert next_deadline(1000, 4500, 1000) == (5000, 3)


@given(st.integers(0, 10**15), st.integers(0, 10**9), st.integers(1, 10**8))
def test_next_deadline_is_in_the_future_on_the_grid_and_counts_the_skipped(d, late, period):
    now = d + late
    nxt, skipped = next_deadline(d, now, period)
    assert nxt > now  # never a deadline already passed: no ticks back to back
    assert nxt - period <= now  # the first one after now: nothing skipped needlessly
    assert (nxt - d) % period == 0
    assert skipped == (nxt - d) // period - 1


@pytest.mark.parametrize("spin_ns", [0, 300_000, 2_000_000])  # 2 ms: more than the sleep itself
def test_the_sleeper_never_wakes_before_its_deadline(spin_ns):
    sleeper = DeadlineSleeper(spin_ns)
    for _ in range(20):
        deadline = time.monotonic_ns() + 1_000_000
        sleeper.sleep_until(deadline)
        assert time.monotonic_ns() >= deadline
    sleeper.sleep_until(time.monotonic_ns() - 10**9)  # a past deadline returns at once


def test_realtime_not_requested_degrades_cleanly():
    rt = make_realtime(False, 45)
    assert not rt.fifo and "not requested" in rt.reason and rt.priority == 0


def test_realtime_applies_to_the_calling_thread_only():
    out = {}

    def body():
        out["rt"] = make_realtime(None, 10)
        out["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    rt = out["rt"]
    if rt.fifo:  # allowed here (root or RLIMIT_RTPRIO)
        assert out["policy"] == os.SCHED_FIFO and rt.reason is None
    else:  # refused: a degraded run, with the reason
        assert out["policy"] == os.SCHED_OTHER and "SCHED_FIFO" in rt.reason
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the main thread is untouched


def test_loop_stats_ring_keeps_the_last_samples_in_order():
    st_ = LoopStats(capacity=5)
    for i in range(8):
        st_.record(PERIOD_NS + i, i, i, i, i, i, i, i)
    w = st_.window()
    assert list(w["late"]) == [3, 4, 5, 6, 7]
    assert list(st_.window(6)["late"]) == [6, 7]
    s = st_.summary()
    assert s["ticks"] == 5 and s["jitter_us"]["max"] == 0.007


def test_periods_after_a_skip_are_not_jitter():
    st_ = LoopStats(capacity=10)
    st_.record(0, 5, 1, 1, 1, 1, 1, 1)  # 0 = the previous deadline was skipped
    st_.record(PERIOD_NS + 2000, 5, 1, 1, 1, 1, 1, 1)
    assert st_.summary()["jitter_us"]["n"] == 1


def test_distribution_of_nothing_is_empty():
    assert distribution(np.array([], dtype=np.int64))["p99"] is None


def test_mailbox_latest_wins_and_wakes_once_per_take():
    wakes = []
    box = Mailbox()
    box.put("a")  # no reader yet: nothing to wake
    box.set_waker(lambda: wakes.append(1))
    box.put("b")
    box.put("c")  # not re-armed: no second wake
    assert wakes == [1] and box.take() == "c"
    box.put("d")
    assert wakes == [1, 1]


def test_mailbox_backlog_keeps_every_frame_until_the_reader_is_too_far_behind():
    box = Mailbox(backlog=4)
    box.set_waker(lambda: None)
    for i in range(3):
        box.put(i)
    assert box.drain() == [0, 1, 2] and box.drain() == [] and box.take() == 2
    for i in range(6):  # the reader fell 6 frames behind a backlog of 4
        box.put(i)
    assert box.drain() == [2, 3, 4, 5] and box.overwritten == 2


def test_event_queue_is_bounded_and_counts_drops():
    q = EventQueue(maxlen=3, clock=lambda: 7)
    for i in range(5):
        q.post("e", i=i)
    assert [f["i"] for _, _, f in q.drain()] == [0, 1, 2] and q.dropped == 2
    assert q.drain() == []


def test_a_refused_fifo_request_is_reported_not_raised(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    rt = make_realtime(None, 45, cpu=10_000)
    assert not rt.fifo and rt.priority == 0 and rt.cpu is None
    assert "SCHED_FIFO refused" in rt.reason and "cannot pin" in rt.reason


def test_the_bus_threads_get_the_loops_priority_or_a_reason():
    """The tick waits on the servo-bus threads: share_fifo raises them (by native ID) with it."""
    ready, done, out = threading.Event(), threading.Event(), {}

    def bus_thread():
        ready.set()
        done.wait(5)
        out["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=bus_thread)
    t.start()
    ready.wait(5)
    raised, err = share_fifo([t.native_id, None], 10)  # None: a thread not started yet
    done.set()
    t.join()
    if raised:
        assert err is None and out["policy"] == os.SCHED_FIFO
    else:
        assert "thread" in err and out["policy"] == os.SCHED_OTHER


def test_a_refused_bus_thread_raise_is_reported(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    raised, err = share_fifo([12345], 45)
    assert raised == 0 and "12345" in err and "not permitted" in err
