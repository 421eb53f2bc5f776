"""The control thread: read -> control -> write -> world every 10 ms, on absolute deadlines.

The only code that touches the HAL while the daemon runs. Per tick it does O(1) work besides
the controller: drains at most a few commands from `inbox`, bumps counters, writes timings into
preallocated ring buffers and posts one `TickFrame` into the telemetry mailbox. It never logs,
never blocks on the asyncio side and keeps nothing past the tick, so the heap does not grow.
It sleeps until the absolute deadline; deadlines that pass during a long tick are skipped and
counted (an "overrun"), never caught up back to back; a streak of overruns makes the robot sit
down. The tick's shape and what it costs: docs/design/control-loop.md.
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
from scarabd.telemetry import POSE_ODOMETRY, EventQueue, LoopTiming, Mailbox, TickFrame, distribution

STAT_FIELDS = ("period", "late", "read", "control", "write", "world", "post", "cpu")
# Ticks between feeds of the temperature/load watch: 10 Hz from a HAL that fills arrays in place
# (health_into, the emulator). A HAL that only builds per-servo records (health(), the Dynamixel
# HAL: too slow for the tick, docs/design/control-loop.md) is polled once a second by its own
# thread, off the control thread, which then runs the watch.
HEALTH_EVERY, HEALTH_RECORDS_S = 10, 1.0
# ControlLoop._ends: the tick's wake-up, then the end of each timed phase (monotonic ns);
# _WITHIN marks a step inside a phase (no stamp)
_WAKE, _READ, _CONTROL, _WRITE, _WORLD = range(5)
_WITHIN = 0
_NO_ARG = object()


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
        self._ends = [0] * 5  # see _WAKE.._WORLD
        self._clock = time.monotonic_ns  # the tick's clock (_tick's argument)
        self._cpu_ns = 0  # the latest controller step's CPU time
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
        """One tick: read, drain commands, control, write, advance, post. Each step runs in
        `_phase`, which stamps the end of its phase and turns an exception into ERROR: no more
        writes, the operator decides; the tick goes on, so the world advances and a frame is posted."""
        self.tick += 1
        ends, self._clock = self._ends, clock
        ends[_WAKE] = now
        sample = self._phase(_WITHIN, "hal read", self._read_joints)  # None: in ERROR, or it failed
        self._phase(_WITHIN, "hal read", self._count_lost, sample)
        self._phase(_READ, "safety watch", self._watch, sample)
        self._drain_inbox()
        goals = self._phase(_CONTROL, "controller", self._control, sample)
        self._phase(_WRITE, "hal write", self._write, goals)
        self._phase(_WORLD, "hal advance", self.hal.advance)
        self.heartbeat_ns = ends[_WORLD]
        t = self._post(now, sample, period, now - deadline)
        post = clock() - ends[_WORLD]
        self.stats.record(t.period, t.late, t.read, t.control, t.write, t.world, post, t.cpu)

    def _phase(self, end: int, name: str, step, arg=_NO_ARG):
        """step(arg) -> its result, or None if it raised: then the supervisor goes to ERROR with
        "<name>: <type>: <message>". Then stamps the end of phase `end` (_READ.._WORLD) into _ends.
        (One optional argument, not *args: this runs six times a tick.)"""
        try:
            result = step() if arg is _NO_ARG else step(arg)
        except Exception as exc:
            self.sup.fail(f"{name}: {type(exc).__name__}: {exc}")
            result = None
        if end != _WITHIN:
            self._ends[end] = self._clock()
        return result

    # --- the steps of a tick (each does nothing when there is nothing to do) ------------------
    def _read_joints(self):
        sup = self.sup
        if sup.state is Lifecycle.ERROR:
            return None
        # The bus schedule reads the joints of swinging legs every tick (last tick's states).
        self.hal.set_swinging(swinging_legs(sup.ctl))
        return self.hal.read()

    def _count_lost(self, sample) -> None:  # its own step: a failure here keeps the sample
        if sample is not None:
            self.sup.joints_lost(sample.ok, sample.misses)

    def _watch(self, sample) -> None:
        """The per-tick safety watch, and the temperature/load watch when its data is due."""
        if sample is None:
            return
        sup = self.sup
        sup.watch(sample)
        if self._health_in_tick and self.tick % HEALTH_EVERY == 0:
            self.hal.health_into(sup.health_temperature, sup.health_load, sup.health_shutdown)
            sup.check_health(HEALTH_EVERY * self.period_ns / 1e9)
        elif self._health_ready.is_set():
            self._health_ready.clear()
            sup.check_health(HEALTH_RECORDS_S)

    def _control(self, sample):
        """-> the goals of a controller step at the tick's wake-up (timed on the thread's CPU
        clock), None without a sample or in ERROR."""
        sup, goals = self.sup, None
        c0 = time.thread_time_ns()
        try:
            if sample is not None and sup.state is not Lifecycle.ERROR:
                goals = sup.step(self._ends[_WAKE], sample.position)
        finally:
            self._cpu_ns = time.thread_time_ns() - c0
        if sup.finished:  # not reached when the step raised: the ERROR that follows is never finished
            self.finished.set()
        return goals

    def _write(self, goals) -> None:
        if goals is not None:
            self.hal.write(goals)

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

    def _post(self, now: int, sample, period: int, late: int) -> LoopTiming:
        """Put this tick's frame (plain, copied data) into the mailbox; -> its loop timing."""
        sup, st, ends = self.sup, self.stats, self._ends
        ctl = sup.ctl
        try:
            pose = self.hal.pose()
        except Exception:
            pose = None
        if pose is None:
            self.odometry.update(ctl)
            pose = self.odometry.pose()
        timing = LoopTiming(
            period=period, late=late, overruns=st.overruns, skipped=st.skipped,
            read=ends[_READ] - now, control=ends[_CONTROL] - ends[_READ], write=ends[_WRITE] - ends[_CONTROL],
            world=ends[_WORLD] - ends[_WRITE], cpu=self._cpu_ns, fifo=bool(self.rt and self.rt.fifo))
        self.mailbox.put(tick_frame(self.tick, now, sup, sample, pose, timing))
        return timing


def tick_frame(tick: int, now: int, sup: Supervisor, sample, pose, timing: LoopTiming) -> TickFrame:
    """The frame a tick posts: plain data copied from the supervisor, its controller and the
    HAL's sample (None without one), so the reader owns it. One function, so that `scarab bench
    controller` times what the loop builds."""
    ctl = sup.ctl
    got = sample is not None
    return TickFrame(
        seq=tick, t_ns=now, tick=tick, lifecycle=sup.state.value, torque=sup.torque_on,
        snapshot=ctl.snapshot(), measured=(sample.position if got else ctl.measured).tolist(),
        hal_time=float(sample.t) if got else None, pose=pose, command=sup.command_state(now),
        loop=timing, age=sample.age.tolist() if got else None, ok=sample.ok.tolist() if got else None,
        safety=sup.safety_state(),
        lost=sup.lost_joints if got else None,  # a frozenset: never mutated, safe to hand over
    )
