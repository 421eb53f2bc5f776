"""The control thread: read -> control -> write -> world every 10 ms, on absolute deadlines.

The only code that touches the HAL while the daemon runs. Per tick it does O(1) work besides
the controller: drains at most a few commands from `inbox`, bumps counters, writes timings into
preallocated ring buffers and posts one `TickFrame` into the telemetry mailbox. It never logs,
never blocks on the asyncio side and never allocates anything that outlives the tick (the frame
is replaced by the next one), so the heap does not grow while it runs.

Deadline policy: sleep until the absolute deadline; after the tick, the next deadline is the
next one not yet passed. Deadlines that passed during a long tick are skipped and counted
(an "overrun"), never caught up back to back; a streak of overruns makes the robot sit down.
"""
from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future

import numpy as np

from gait.controller import CommandRejected, LegState, RobotState
from hal.interface import HAL, HealthSource
from scarabd.clock import PERIOD_NS, DeadlineSleeper, RealtimeStatus, make_realtime, next_deadline, share_fifo
from scarabd.lifecycle import Lifecycle, Supervisor
from scarabd.telemetry import POSE_ODOMETRY, EventQueue, Mailbox, TickFrame, distribution

STAT_FIELDS = ("period", "late", "read", "control", "write", "world", "post", "cpu")
# Ticks between feeds of the temperature/load watch: 10 Hz from a HAL that fills arrays in place
# (health_into, the emulator: microseconds). A HAL that only builds per-servo records (health(),
# the Dynamixel HAL: ~1 ms on a loaded machine; its servos are health-read about once a second)
# is polled once a second by its own thread, off the control thread, which then runs the watch.
HEALTH_EVERY, HEALTH_RECORDS_S = 10, 1.0


class LoopStats:
    """Per-tick timings (ns) in ring buffers, plus overrun counters.

    Written by the control thread only; the asyncio side copies windows out of it. A copy may
    straddle a tick being written, which at worst mixes in one sample from the previous lap:
    fine for statistics, and it keeps the control thread free of locks.
    """

    def __init__(self, capacity: int = 6000):
        self.capacity = capacity
        self.buf = {f: np.zeros(capacity, dtype=np.int64) for f in STAT_FIELDS}
        self._cols = tuple(self.buf[f] for f in STAT_FIELDS)
        self.count = 0
        self.overruns = 0  # ticks that ran past the next deadline
        self.skipped = 0  # deadlines skipped because of them
        self.consecutive = 0
        self.max_consecutive = 0

    def record(self, *values: int) -> None:
        i = self.count % self.capacity
        for col, v in zip(self._cols, values):
            col[i] = v
        self.count += 1

    def window(self, start: int | None = None, end: int | None = None) -> dict[str, np.ndarray]:
        """Samples of ticks [start, end) still in the ring (default: all it holds), in order."""
        end = self.count if end is None else end
        lo = max(end - self.capacity, 0 if start is None else start)
        idx = np.arange(lo, end) % self.capacity
        return {f: self.buf[f][idx] for f in STAT_FIELDS}

    def summary(self, start: int | None = None, end: int | None = None, period_ns: int = PERIOD_NS) -> dict:
        w = self.window(start, end)
        periods = w["period"][w["period"] > 0]  # 0 = previous deadline was skipped
        return {
            "ticks": int(len(w["late"])),
            "jitter_us": distribution(np.abs(periods - period_ns)),
            "late_us": distribution(w["late"]),
            "phase_us": {p: distribution(w[p]) for p in ("read", "control", "write", "world", "post")},
            "control_cpu_us": distribution(w["cpu"]),
        }


class Odometry:
    """Dead reckoning from the commanded velocity, for HALs that know no trunk pose."""

    def __init__(self, dt: float = PERIOD_NS / 1e9):
        self.dt = dt
        self.x = self.y = self.yaw = 0.0

    def update(self, ctl) -> None:
        if ctl.state is RobotState.WALKING:
            v = ctl.velocity
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            self.x += (v.vx * c - v.vy * s) * self.dt
            self.y += (v.vx * s + v.vy * c) * self.dt
            self.yaw += v.yaw_rate * self.dt

    def pose(self):
        return (POSE_ODOMETRY, float(self.x), float(self.y), None, float(self.yaw), None)


_SWINGING = (LegState.SWING_UP, LegState.SWING_DOWN)


def swinging_legs(ctl) -> set[int]:
    return {k for k, s in enumerate(ctl.leg_states) if s in _SWINGING}


class ControlLoop:
    def __init__(
        self,
        hal: HAL,
        supervisor: Supervisor,
        events: EventQueue,
        *,
        fifo: bool | None = None,
        rt_priority: int = 45,
        rt_cpu: int | None = None,
        mlock: bool = False,
        timer_slack_ns: int = 1000,
        spin_ns: int = 0,
        max_consecutive_overruns: int = 25,
        period_ns: int = PERIOD_NS,
        stats_capacity: int = 6000,
        commands_per_tick: int = 8,
    ):
        self.hal = hal
        self.sup = supervisor
        self.events = events
        self.period_ns = period_ns
        self._rt_request = (fifo, rt_priority, rt_cpu, timer_slack_ns, mlock)
        self.spin_ns = spin_ns
        self.max_consecutive_overruns = max_consecutive_overruns
        self.commands_per_tick = commands_per_tick
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.mailbox = Mailbox()
        self.stats = LoopStats(stats_capacity)
        self.odometry = Odometry(period_ns / 1e9)
        self.tick = 0
        self.heartbeat_ns = 0
        self._last_wake = 0
        self.rt: RealtimeStatus | None = None
        self.started = threading.Event()  # real-time setup done, first deadline armed
        self.finished = threading.Event()  # a requested shutdown completed (seated, torque off)
        self._running = True
        self._thread = threading.Thread(target=self._run, name="scarabd-control", daemon=True)
        self._health_in_tick = hal.health_source is HealthSource.IN_TICK
        self._health_ready = threading.Event()  # the poller filled the supervisor's health arrays
        self._health_thread = None
        if hal.health_source is HealthSource.POLLED:
            self._health_thread = threading.Thread(target=self._poll_health, name="scarabd-health", daemon=True)
        supervisor.limit_torque = hal.limit_torque
        supervisor.watch_lifted = hal.feels_load

    # --- used from other threads --------------------------------------------------------------
    def submit(self, cmd: str, args: dict, rx_ns: int) -> Future:
        """Queue a validated command for the next tick; the future resolves to
        ("ok", result) or (error code, message)."""
        fut: Future = Future()
        self.inbox.put((cmd, args, rx_ns, fut))
        return fut

    def start(self) -> None:
        self._thread.start()
        if self._health_thread is not None:
            self._health_thread.start()

    def _poll_health(self) -> None:
        from scarabd.safety import health_arrays

        sup = self.sup
        while self._running:
            time.sleep(HEALTH_RECORDS_S)
            try:
                # Values may be a tick apart from the loop's view: fine for temperatures.
                health_arrays(self.hal.health(), sup.health_temperature, sup.health_load, sup.health_shutdown)
            except Exception:
                continue  # the HAL is closing or failed: the loop reports that itself
            self._health_ready.set()

    def stop(self, timeout: float = 2.0) -> None:
        self._running = False
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # --- the thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        fifo, prio, cpu, slack, mlock = self._rt_request
        self.rt = make_realtime(fifo, prio, cpu, slack, mlock)
        extra = {}
        bus_threads = self.hal.bus_thread_ids()
        if self.rt.fifo and bus_threads:
            # the tick waits on the bus threads' serial I/O: they run at the loop's priority
            extra["bus_threads_fifo"], err = share_fifo(bus_threads.values(), self.rt.priority)
            if err:
                extra["bus_threads_error"] = err
        self.events.post("realtime", **self.rt.as_dict(), **extra)
        sleeper = DeadlineSleeper(self.spin_ns)
        clock = time.monotonic_ns
        deadline = clock() + self.period_ns
        prev_deadline = None
        self.started.set()
        while self._running:
            sleeper.sleep_until(deadline)
            now = clock()
            period = now - self._last_wake if prev_deadline == deadline - self.period_ns else 0
            self._last_wake, prev_deadline = now, deadline
            try:
                self._tick(now, deadline, period, clock)
            except Exception as exc:  # a bug outside the guarded phases: keep the loop alive
                self.sup.fail(f"control loop: {type(exc).__name__}: {exc}")
            deadline, skipped = next_deadline(deadline, clock(), self.period_ns)
            self._count_overrun(skipped)

    def _count_overrun(self, skipped: int) -> None:
        st = self.stats
        if not skipped:
            st.consecutive = 0
            return
        st.overruns += 1
        st.skipped += skipped
        st.consecutive += 1
        st.max_consecutive = max(st.max_consecutive, st.consecutive)
        if st.consecutive == 1:  # the phases of the tick that overran say where time went
            i = (st.count - 1) % st.capacity
            us = {f: int(st.buf[f][i]) // 1000 for f in ("late", "read", "control", "write", "world", "post")}
            self.events.post("overrun", skipped=skipped, tick=self.tick, phase_us=us)
        if st.consecutive == self.max_consecutive_overruns:
            self.sup.overruns_exceeded(st.consecutive)

    def _tick(self, now: int, deadline: int, period: int, clock) -> None:
        sup, hal = self.sup, self.hal
        self.tick += 1
        sample = None
        if sup.state is not Lifecycle.ERROR:
            try:
                # The bus schedule reads the joints of swinging legs every tick (last tick's states).
                hal.set_swinging(swinging_legs(sup.ctl))
                sample = hal.read()
                sup.joints_lost(sample.ok, sample.misses)
            except Exception as exc:  # the bus failed: stop writing, let the operator decide
                sup.fail(f"hal read: {type(exc).__name__}: {exc}")
            if sample is not None:
                try:
                    sup.watch(sample)
                    if self._health_in_tick and self.tick % HEALTH_EVERY == 0:
                        hal.health_into(sup.health_temperature, sup.health_load, sup.health_shutdown)
                        sup.check_health(HEALTH_EVERY * self.period_ns / 1e9)
                    elif self._health_ready.is_set():
                        self._health_ready.clear()
                        sup.check_health(HEALTH_RECORDS_S)
                except Exception as exc:
                    sup.fail(f"safety watch: {type(exc).__name__}: {exc}")
        t1 = clock()

        self._drain_inbox()
        goals = None
        c0 = time.thread_time_ns()
        if sample is not None and sup.state is not Lifecycle.ERROR:
            try:
                goals = sup.step(now, sample.position)
            except Exception as exc:
                sup.fail(f"controller: {type(exc).__name__}: {exc}")
                goals = None
        cpu = time.thread_time_ns() - c0
        if sup.finished:
            self.finished.set()
        t2 = clock()

        if goals is not None:
            try:
                hal.write(goals)
            except Exception as exc:
                sup.fail(f"hal write: {type(exc).__name__}: {exc}")
        t3 = clock()
        try:
            hal.advance()
        except Exception as exc:
            sup.fail(f"hal advance: {type(exc).__name__}: {exc}")
        t4 = clock()

        self.heartbeat_ns = t4
        self._post(now, sample, sup, (period, now - deadline, t1 - now, t2 - t1, t3 - t2, t4 - t3, cpu))
        self.stats.record(period, now - deadline, t1 - now, t2 - t1, t3 - t2, t4 - t3, clock() - t4, cpu)

    def _drain_inbox(self) -> None:
        sup = self.sup
        for _ in range(self.commands_per_tick):
            try:
                cmd, args, rx_ns, fut = self.inbox.get_nowait()
            except queue.Empty:
                return
            if not fut.set_running_or_notify_cancel():
                continue  # the client side gave up: a stale command must not run late
            try:
                fut.set_result(("ok", sup.apply(cmd, args, rx_ns)))
            except CommandRejected as exc:
                fut.set_result(("rejected", str(exc)))
            except ValueError as exc:
                fut.set_result(("bad_args", str(exc)))
            except Exception as exc:  # a bug: answer, and keep the loop alive
                fut.set_result(("internal", f"{type(exc).__name__}: {exc}"))

    def _post(self, now: int, sample, sup: Supervisor, times: tuple) -> None:
        ctl = sup.ctl
        pose = None
        try:
            pose = self.hal.pose()
        except Exception:
            pose = None
        if pose is None:
            self.odometry.update(ctl)
            pose = self.odometry.pose()
        measured = sample.position.tolist() if sample is not None else ctl.measured.tolist()
        hal_time = float(sample.t) if sample is not None else None
        st = self.stats
        period, late, read, control, write, world, cpu = times
        loop = (period, late, st.overruns, st.skipped, read, control, write, world, cpu,
                bool(self.rt and self.rt.fifo))
        age = sample.age.tolist() if sample is not None else None
        ok = sample.ok.tolist() if sample is not None else None
        lost = sup.lost_joints if sample is not None else None  # a frozenset: never mutated, safe to hand over
        self.mailbox.put(TickFrame(self.tick, now, self.tick, sup.state.value, sup.torque_on,
                                   ctl.snapshot(), measured, hal_time, pose, sup.command_state(now),
                                   loop, age, ok, sup.safety_state(), lost))
