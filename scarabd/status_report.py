"""The daemon's status: the dict of the `status` reply and topic, and systemd's STATUS= line.

Read on the asyncio thread from the latest tick frame plus a few live attributes of the
control side (one attribute read each, safe across threads), so a status asked for right after
a reply never lags the command it answered.
"""
from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING

from gait.patterns import GAIT_NAMES
from scarabd import telemetry as tel
from scarabd.config import estimator_names
from scarabd.estimator_slots import EstimatorSlots, compact_name

if TYPE_CHECKING:
    from scarabd.daemon import Daemon

VERSION = "0.1.0"


def status_report(d: Daemon) -> dict:
    """The status dict (schema `tel.SCHEMA`, type "status")."""
    f, loop, sup = d.latest, d.loop, d.sup
    now = time.monotonic_ns()
    estimator = _estimator(f, sup, d.t0_ns, now)
    robot = _robot(f, sup)
    if robot is not None and estimator is not None:
        robot["estimator"] = estimator["name"]  # live, as below: a fallback changes it between frames
    return {
        "schema": tel.SCHEMA,
        "type": "status",
        "t": (now - d.t0_ns) / 1e9,
        "version": VERSION,
        "pid": os.getpid(),
        "hal": d.hal.kind,
        "lifecycle": sup.state.value,
        "torque": sup.torque_on,
        "error": sup.error,
        "shutting_down": d.stopping,
        "robot": robot,
        "safety": sup.safety_state(),
        "calibration": sup.calibration_status(),  # scarabd.calibration: the run in progress or the last one
        "estimator": estimator,
        "estimator_update_us": _update_cost(sup),
        # live, as the robot state: a status just after `walk` shows the walk it answered
        "command": sup.command_state(now) if f is not None else None,
        "pose": tel.pose_dict(f.pose) if f is not None else None,
        "realtime": loop.rt.as_dict() if loop.rt else None,
        "loop": _loop(d),
        "counters": {**d.counters, "deadman_stops": sup.deadman_stops,
                     "telemetry_overwritten": loop.mailbox.overwritten,
                     "events_dropped": d.events.dropped},
        "limits": d.rules.limits.as_dict(),
        "deadman_timeout_s": d.cfg.deadman_timeout,
        "gaits": list(GAIT_NAMES),
        "modes": list(d.rules.modes),
        "estimators": estimator_names(),
        "faults": list(d.rules.faults) if d.cfg.fault_injection else [],
        "endpoints": {"command": d.cfg.command_endpoint, "telemetry": d.cfg.telemetry_endpoint},
        "curve": d.curve is not None,
        "watchdog": _watchdog(d),
    }


def _slots(sup) -> EstimatorSlots | None:
    slots = sup.ctl.estimator if sup.ctl is not None else None
    return slots if isinstance(slots, EstimatorSlots) else None


def _update_cost(sup) -> dict | None:
    """CPU per estimator update of each leg since its model was installed (the guard's clock)."""
    slots = _slots(sup)
    return slots.update_cost() if slots is not None else None


def _estimator(f: tel.TickFrame | None, sup, t0_ns: int, now_ns: int) -> dict | None:
    """The tick's estimator map (tel.estimator_status) with the per-leg parts read live: "name"
    and "active" (what decides each leg now: `threshold` in fallback), "model" (the active
    slot's), "fallback" (reason or None), and "legs" (EstimatorSlots.leg_report, "since_ns"
    turned into "since_t" on this status's t axis and "for_s")."""
    if f is None:
        return None
    out = tel.estimator_status(f.snapshot)
    slots = _slots(sup)
    if out is None or slots is None:
        return out
    legs = slots.leg_report()
    for leg in legs.values():
        fb = leg["fallback"]
        if fb is not None:
            since = fb.pop("since_ns")
            fb["since_t"] = None if since is None else (since - t0_ns) / 1e9
            fb["for_s"] = None if since is None else max(0, now_ns - since) / 1e9
    deciding = [leg["estimator"] for leg in legs.values()]
    return {**out, "name": compact_name(deciding), "active": dict(zip(legs, deciding)),
            "model": {name: leg["model"] for name, leg in legs.items()},
            "fallback": {name: None if leg["fallback"] is None else leg["fallback"]["reason"]
                         for name, leg in legs.items()},
            "legs": legs}


def _robot(f: tel.TickFrame | None, sup) -> dict | None:
    if f is None:
        return None
    s = f.snapshot
    robot = {k: s[k] for k in ("state", "gait", "mode", "swing", "phase", "estimator", "swings")}
    # The latest frame may predate a command just answered: the state itself is read live.
    robot["state"] = sup.ctl.state.value
    return robot


def _loop(d: Daemon) -> dict:
    loop = d.loop
    st = loop.stats
    return {
        "ticks": loop.tick,
        "overruns": st.overruns,
        "skipped": st.skipped,
        "max_consecutive_overruns": st.max_consecutive,
        "last_second": st.summary(st.count - 100),
    }


def _watchdog(d: Daemon) -> dict | None:
    w = d.watchdog
    if w is None:
        return None
    return {"interval_s": d.watchdog_interval_s, "healthy": w.reason is None,
            "reason": w.reason, "pings_withheld": w.pings_withheld}


def status_line(d: Daemon, lifecycle: str | None = None) -> str:
    """One line for `systemctl status` (STATUS=)."""
    rt = d.loop.rt
    fifo = "fifo" if rt is not None and rt.fifo else "no fifo"
    return f"{lifecycle or d.sup.state.value}; hal {d.hal.kind}; {fifo}; {d.cfg.command_endpoint}"
