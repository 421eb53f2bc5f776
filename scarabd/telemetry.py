"""Telemetry `scarab-telemetry/1`: the hand-off from the control thread and the messages.

The control thread never touches a socket (pyzmq sockets are not thread-safe, and a send must
never delay a tick). Each tick it puts a `TickFrame` of plain, copied data into a single-slot
`Mailbox` (latest wins, never blocks) and transitions into a bounded `EventQueue`; the asyncio
side turns them into msgpack messages on the topics tick, state, status and event. Within
schema 1 keys are only added; readers ignore unknown keys.

Topics and message shapes: docs/design/protocols.md ("Telemetry").
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from gait.robot import LEG_NAMES
from hal.interface import POSE_GROUND_TRUTH  # noqa: F401 (re-exported: the HAL labels the pose it knows)

SCHEMA = "scarab-telemetry/1"
TOPIC_TICK, TOPIC_STATE, TOPIC_STATUS, TOPIC_EVENT = "tick", "state", "status", "event"
TOPICS = (TOPIC_TICK, TOPIC_STATE, TOPIC_STATUS, TOPIC_EVENT)
PHASES = ("read", "control", "write", "world")
POSE_ODOMETRY = "commanded_odometry"  # the commanded velocity integrated while walking


# --- hand-off from the control thread -----------------------------------------------------------


@dataclass(slots=True, kw_only=True)
class LoopTiming:
    """One tick's timing (ns) and the loop's counters, as the tick message's "loop" map has them."""

    period: int  # wake-up to wake-up; 0 when the previous deadline was skipped
    late: int  # wake-up past the deadline
    overruns: int  # ticks so far that ran past the next deadline (LoopStats.overruns)
    skipped: int  # deadlines skipped because of them (LoopStats.skipped)
    read: int  # the timed phases of the tick (PHASES)
    control: int
    write: int
    world: int
    cpu: int  # the controller step's thread CPU time
    fifo: bool  # the control thread runs SCHED_FIFO


@dataclass(slots=True, kw_only=True)
class TickFrame:
    """What one tick hands to the asyncio side: plain data, owned by the reader once posted."""

    seq: int
    t_ns: int  # the tick's wake-up, monotonic
    tick: int
    lifecycle: str  # Lifecycle value
    torque: bool
    snapshot: dict  # Controller.snapshot()
    measured: list  # 18 joint positions (the sample's, else the controller's)
    hal_time: float | None  # the sample's HAL time; None without a HAL sample
    pose: tuple | None  # (source, x, y, z, yaw, tilt), see pose_dict
    command: dict  # Supervisor.command_state()
    loop: LoopTiming
    # per joint: ticks since the sample was read (0 = fresh) and False if its latest read got
    # no good reply (stale now; one dropped reply does that); None without a HAL sample
    age: list | None = None
    ok: list | None = None
    safety: dict | None = None  # scarabd.safety.SafetyWatch.snapshot(): what the safety layers did
    # joints the supervisor counts as lost (Supervisor.lost_joints: LOST_AFTER_READS failed reads
    # in a row), the ones servo_lost announced; None without a HAL sample
    lost: frozenset | None = None


class Mailbox:
    """The hand-off of tick frames: a latest-wins slot plus a bounded backlog of the frames the
    reader has not taken yet, so every tick is published (a recording has no holes) as long as
    the reader is less than `backlog` ticks behind; beyond that the oldest are overwritten and
    counted. put() never blocks, allocates nothing that outlives the backlog, and wakes the
    reader at most once per take()/drain()."""

    def __init__(self, backlog: int = 64):
        self._value: Any = None
        self._backlog: deque = deque(maxlen=backlog)
        self.overwritten = 0  # frames dropped unpublished because the reader was too far behind
        self._armed = False
        self._wake: Callable[[], None] | None = None

    def set_waker(self, wake: Callable[[], None] | None) -> None:
        self._wake = wake
        self._armed = wake is not None

    def put(self, value: Any) -> None:
        q = self._backlog
        if self._wake is not None and len(q) == q.maxlen:
            self.overwritten += 1  # (a drain racing this check can make it count one too many)
        q.append(value)  # deque append/popleft are atomic under the GIL
        self._value = value  # one reference store: atomic under the GIL
        if self._armed:
            self._armed = False
            wake = self._wake
            if wake is not None:
                wake()

    def take(self) -> Any:
        """The latest value (possibly one already taken: compare its seq). Arms the waker
        before reading, so a put racing with this call still wakes the reader."""
        self._armed = self._wake is not None
        return self._value

    def drain(self) -> list:
        """Every frame put since the last drain (at most `backlog`), oldest first; arms the waker."""
        self._armed = self._wake is not None
        q, out = self._backlog, []
        while q:
            out.append(q.popleft())
        return out


class EventQueue:
    """Bounded FIFO of (t_ns, name, fields) from the control thread; drops (and counts) when full."""

    def __init__(self, maxlen: int = 256, clock: Callable[[], int] | None = None):
        import time

        self._q: deque = deque()
        self.maxlen = maxlen
        self.dropped = 0
        self._clock = clock or time.monotonic_ns

    def post(self, name: str, **fields) -> None:
        if len(self._q) >= self.maxlen:
            self.dropped += 1
            return
        self._q.append((self._clock(), name, fields))

    def drain(self) -> list:
        out = []
        q = self._q
        while q:
            out.append(q.popleft())
        return out


# --- messages -------------------------------------------------------------------------------------


def _leg(snap_leg: dict, measured: list, goal: list, k: int, age: list | None, ok: list | None) -> dict:
    i = 3 * k
    return {
        "state": snap_leg["state"],
        "contact": snap_leg["contact"],
        "measured": measured[i : i + 3],
        "age": None if age is None else age[i : i + 3],
        "ok": None if ok is None else ok[i : i + 3],
        "goal": goal[i : i + 3],
        "expected": snap_leg["expected"],
        "error": snap_leg["error"],
    }


def pose_dict(pose: tuple | None) -> dict | None:
    """(source, x, y, z, yaw, tilt) -> the message's pose map; z and tilt may be None."""
    if pose is None:
        return None
    source, x, y, z, yaw, tilt = pose
    return {"source": source, "position": [x, y, z], "yaw": yaw, "tilt": tilt}


def tick_message(f: TickFrame, t0_ns: int) -> dict:
    s = f.snapshot
    goal = s["goals"]
    legs = s["legs"]
    t = f.loop
    return {
        "schema": SCHEMA,
        "type": "tick",
        "t": (f.t_ns - t0_ns) / 1e9,
        "t_mono_ns": f.t_ns,
        "tick": f.tick,
        "hal_time": f.hal_time,
        "lifecycle": f.lifecycle,
        "torque": f.torque,
        "robot": {
            "state": s["state"], "gait": s["gait"], "mode": s["mode"], "swing": s["swing"],
            "phase": s["phase"], "frame": s["frame"], "estimator": s["estimator"],
            "ctl_tick": s["tick"], "swings": s["swings"],
        },
        "command": f.command,
        "legs": {name: _leg(legs[name], f.measured, goal, k, f.age, f.ok) for k, name in enumerate(LEG_NAMES)},
        "stale": None if f.age is None else sum(1 for a in f.age if a > 0),
        "lost": None if f.lost is None else len(f.lost),
        "contact": [legs[name]["contact"] for name in LEG_NAMES],
        "pose": pose_dict(f.pose),
        # {"name", "active": {leg: name}, "fallback": {leg: reason | None}, "shadow": None |
        #  {"name", "legs": {leg: None | {"name", "expected", "error", "contact"}}}} (hot swap)
        "estimator": s.get("estimator_detail"),
        "safety": f.safety,
        "loop": {
            "period_us": t.period / 1e3, "late_us": t.late / 1e3, "overruns": t.overruns,
            "skipped": t.skipped, "fifo": t.fifo, "control_cpu_us": t.cpu / 1e3,
            "phase_us": {"read": t.read / 1e3, "control": t.control / 1e3, "write": t.write / 1e3,
                         "world": t.world / 1e3},
        },
    }


def estimator_status(snapshot: dict) -> dict | None:
    """The status topic's estimator map: the tick message's, with the shadow reduced to its name."""
    d = snapshot.get("estimator_detail")
    if d is None:
        return None
    shadow = d["shadow"]
    return {"name": d["name"], "active": d["active"], "fallback": d["fallback"],
            "shadow": None if shadow is None else shadow["name"],
            "shadow_legs": None if shadow is None else [k for k, v in shadow["legs"].items() if v is not None]}


def event_message(t_ns: int, t0_ns: int, name: str, fields: dict) -> dict:
    return {"schema": SCHEMA, "type": "event", "t": (t_ns - t0_ns) / 1e9, "event": name, **fields}


def distribution(samples_ns) -> dict:
    """p50/p99/p99.9/max/mean in microseconds of a sample window (None when empty)."""
    import numpy as np  # here, so that scarabctl (which needs the topic names) starts fast

    if samples_ns.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "p999": None, "max": None}
    us = samples_ns / 1e3
    p50, p99, p999 = np.percentile(us, (50, 99, 99.9))
    return {"n": int(us.size), "mean": float(us.mean()), "p50": float(p50), "p99": float(p99),
            "p999": float(p999), "max": float(us.max())}


def json_safe(obj):
    """msgpack-decoded telemetry -> JSON-encodable data (NaN/inf -> null, bytes -> hex)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj
