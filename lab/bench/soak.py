"""`scarab bench soak`: the daemon walks the emulated robot for minutes through the wire-level
emulator with bus faults, and the telemetry has to account for everything that happened.

    scarab bench soak --minutes 10 [--faults drop=0.01,corrupt=0.01] --json PATH

Processes, as on the robot: `scarab emulate` serves the two servo buses on ptys with the faults
injected into its replies; `scarabd --hal dynamixel` drives them through the unmodified
dynamixel-sdk. This process is only a client: it stands the robot up, keeps a walk command fed
(turning slowly, so the flat world never runs out), and subscribes to the `tick` and `event`
topics. If a safety layer stops the robot, it is stood up again and the walk goes on: the soak
counts those stops and checks that each one is explained by a `safety` event.

Result `scarab-bench-soak/3`: ticks, loop jitter p50/p99/p99.9/max and overruns from the tick
telemetry, stale/lost samples, events by name, every safety action with what it saw, stops not
explained by a safety event, crashes (a process exiting on its own, a nonzero exit after
SIGTERM, the ERROR state), estimator fallbacks by cause, the estimator's CPU per leg update
(p50/p99/max) beside the host's own tail of that clock, and a verdict: the loop against the
host's floor measured right before and right after the soak (judged with SCHED_FIFO only).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import msgpack
import numpy as np

SCHEMA = "scarab-bench-soak/3"
DEFAULT_FAULTS = "drop=0.01,corrupt=0.01"
WALK_FRACTION = 0.7  # of the daemon's forward limit
YAW_RATE = 0.02  # rad/s: a wide circle
REFRESH_S = 0.1  # walk refresh (the deadman is 0.5 s)
PERIOD_US = 10_000.0
BIN = Path(sys.executable).parent
# Lifecycle stops a safety layer owns; "sit" and "shutdown" are the operator's (SIGTERM at the end).
OPERATOR_STOPS = ("sit", "shutdown")


class SoakError(RuntimeError):
    """The soak could not be set up (a process did not start); the message says which."""


def _wait_ports(log: Path, proc: subprocess.Popen, timeout: float = 60.0) -> dict[str, str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise SoakError(f"scarab emulate exited with {proc.returncode}: {log.read_text()[-500:]}")
        ports = dict(line.split()[:2] for line in log.read_text().splitlines() if line.startswith(("left ", "right ")))
        if {"left", "right"} <= set(ports):
            return ports
        time.sleep(0.1)
    raise SoakError("scarab emulate printed no pty paths")


class TelemetryTally:
    """Subscriber thread: keeps per-tick loop numbers in arrays and every event message."""

    def __init__(self, endpoint: str, capacity: int):
        import zmq

        self.sub = zmq.Context.instance().socket(zmq.SUB)
        self.sub.linger = 0
        self.sub.rcvhwm = 1_000_000
        for topic in (b"tick", b"event"):
            self.sub.subscribe(topic)
        self.sub.connect(endpoint)
        self.period_us = np.zeros(capacity)
        self.late_us = np.zeros(capacity)
        self.phase_us = {k: np.zeros(capacity) for k in ("read", "control", "write")}
        self.cpu_us = np.zeros(capacity)
        self.n = 0
        self.first_tick = self.last_tick = None
        self.overruns = self.skipped = 0
        self.stale_samples = self.lost_samples = 0
        self.fifo = None
        self.events: list[dict] = []
        self.lifecycles: dict[str, int] = {}
        self.lifecycle = self.robot_state = self.error = None  # of the latest tick
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "TelemetryTally":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sub.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.sub.poll(100):
                continue
            topic, payload = self.sub.recv_multipart()
            msg = msgpack.unpackb(payload)
            if topic == b"event":
                self.events.append(msg)
            else:
                self._tick(msg)

    def _tick(self, m: dict) -> None:
        loop = m["loop"]
        if self.n < len(self.period_us):
            self.period_us[self.n] = loop["period_us"]
            self.late_us[self.n] = loop["late_us"]
            for k, col in self.phase_us.items():
                col[self.n] = loop["phase_us"][k]
            self.cpu_us[self.n] = loop["control_cpu_us"]
            self.n += 1
        self.first_tick = m["tick"] if self.first_tick is None else self.first_tick
        self.last_tick = m["tick"]
        self.overruns, self.skipped, self.fifo = loop["overruns"], loop["skipped"], loop["fifo"]
        self.stale_samples += bool(m.get("stale"))
        self.lost_samples += bool(m.get("lost"))
        self.lifecycles[m["lifecycle"]] = self.lifecycles.get(m["lifecycle"], 0) + 1
        self.lifecycle, self.robot_state = m["lifecycle"], m["robot"]["state"]


def _distribution(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"n": 0, "p50": None, "p99": None, "p999": None, "max": None, "mean": None}
    p50, p99, p999 = np.percentile(values, (50, 99, 99.9))
    return {"n": int(values.size), "p50": float(p50), "p99": float(p99), "p999": float(p999),
            "max": float(values.max()), "mean": float(values.mean())}


def account(events: list[dict]) -> tuple[list[dict], list[dict]]:
    """(safety actions, stops no safety action explains). Every lifecycle change to `stopping`
    or `error` that is not the operator's must follow a `safety` event (or be the loop's
    overrun stop, which also posts one) since the previous stop."""
    actions, unexplained = [], []
    pending = 0
    for m in events:
        name = m.get("event")
        if name == "safety":
            actions.append({k: v for k, v in m.items() if k not in ("schema", "type")})
            pending += 1
        elif name == "lifecycle" and m.get("new") in ("stopping", "error"):
            if m.get("new") == "stopping" and m.get("reason") in OPERATOR_STOPS:
                continue
            if pending:
                pending = 0
            else:
                unexplained.append({k: v for k, v in m.items() if k not in ("schema", "type")})
    return actions, unexplained


def run_soak(minutes: float, faults: str = DEFAULT_FAULTS, progress: Callable[[float], None] | None = None,
             workdir: str | None = None, floor_seconds: float | None = None) -> dict:
    from lab.bench.floor import run_floor
    from lab.bench.loop import TARGETS, adjacent_floor, fallbacks_by_cause, machine_info
    from scarabd.config import DaemonConfig
    from scarabd.ctl import Client, CommandFailed, DaemonUnavailable

    seconds = minutes * 60.0
    # the host's own wake-up jitter right before and right after, as in `bench loop`: the
    # soak is judged against the floor beside it
    floor_s = min(20.0, seconds / 6.0) if floor_seconds is None else floor_seconds
    spin_us = DaemonConfig().spin_us  # the daemon's own way to wait, as in `bench loop`
    floor_before = run_floor(floor_s, True, spin_us, cpu=True)
    tmp = Path(workdir or tempfile.mkdtemp(prefix="scarab-soak-"))
    emu_log, daemon_log = tmp / "emulate.log", tmp / "scarabd.log"
    cmd_ep, tel_ep = f"ipc://{tmp}/command.ipc", f"ipc://{tmp}/telemetry.ipc"
    load_start = os.getloadavg()
    procs: list[subprocess.Popen] = []
    crashes: list[str] = []
    stands, last_stand = 0, -1e9
    tally = None
    client = None
    emu = daemon = None
    status = None
    try:
        with open(emu_log, "w") as f:
            emu = subprocess.Popen([str(BIN / "scarab"), "emulate", "--world", "flat", "--faults", faults],
                                   stdout=f, stderr=subprocess.STDOUT)
        procs.append(emu)
        ports = _wait_ports(emu_log, emu)
        with open(daemon_log, "w") as f:
            daemon = subprocess.Popen(
                [str(BIN / "scarabd"), "--hal", "dynamixel", "--port", f"left={ports['left']}",
                 "--port", f"right={ports['right']}", "--command-endpoint", cmd_ep,
                 "--telemetry-endpoint", tel_ep, "--log-format", "json"], stdout=subprocess.DEVNULL, stderr=f)
        procs.append(daemon)
        client = Client(cmd_ep, timeout=1.0, retries=3)
        end = time.monotonic() + 60.0
        while True:
            if daemon.poll() is not None:
                raise SoakError(f"scarabd exited with {daemon.returncode}: {daemon_log.read_text()[-800:]}")
            try:
                status = client.call("status")
                break
            except DaemonUnavailable:
                if time.monotonic() > end:
                    raise SoakError("scarabd did not answer within 60 s") from None
        vx = WALK_FRACTION * status["limits"]["vx"]
        tally = TelemetryTally(tel_ep, capacity=int(seconds * 100) + 1000).start()
        t0 = time.monotonic()
        next_progress = 0.0
        while (elapsed := time.monotonic() - t0) < seconds:
            for name, p in (("scarab emulate", emu), ("scarabd", daemon)):
                if p.poll() is not None:
                    crashes.append(f"{name} exited with {p.returncode} after {elapsed:.1f} s")
            if crashes:
                break
            try:
                # From the tick telemetry, not `status`: polling status at 10 Hz would add its
                # statistics work to the daemon being measured.
                lifecycle, state = tally.lifecycle, tally.robot_state
                if lifecycle == "error":
                    crashes.append(f"scarabd in the error state after {elapsed:.1f} s: {client.call('status')['error']}")
                    break
                if lifecycle in (None, "inactive") and elapsed - last_stand > 2.0:
                    client.call("stand")  # first, or a safety layer sat it down: stand up, go on
                    stands, last_stand = stands + 1, elapsed
                elif state in ("standing", "walking"):
                    client.call("walk", vx=vx, vy=0.0, yaw_rate=YAW_RATE)
            except CommandFailed:
                pass  # e.g. walk while standing up or stopping: the next refresh tries again
            if progress and elapsed >= next_progress:
                progress(min(1.0, elapsed / seconds))
                next_progress = elapsed + 1.0
            time.sleep(REFRESH_S)
        try:
            status = client.call("status")
        except DaemonUnavailable:
            status = None
    finally:
        daemon_exit = _terminate(daemon, 30.0)
        emu_exit = _terminate(emu, 15.0)
        if client is not None:
            client.close()
        time.sleep(0.2)
        if tally is not None:
            tally.stop()
    if daemon_exit not in (0, None) and not crashes:
        crashes.append(f"scarabd exited with {daemon_exit} after SIGTERM")
    floor_after = run_floor(floor_s, True, spin_us, cpu=True)
    floor = {**adjacent_floor(floor_before, floor_after), "before": floor_before, "after": floor_after}
    if progress:
        progress(1.0)
    periods = tally.period_us[: tally.n]
    jitter = np.abs(periods[periods > 0] - PERIOD_US)
    actions, unexplained = account(tally.events)
    by_name: dict[str, int] = {}
    for m in tally.events:
        by_name[m["event"]] = by_name.get(m["event"], 0) + 1
    by_action: dict[str, int] = {}
    for a in actions:
        by_action[a["action"]] = by_action.get(a["action"], 0) + 1
    ticks_daemon = None if tally.first_tick is None else tally.last_tick - tally.first_tick + 1
    jd = _distribution(jitter)
    fifo = bool(tally.fifo)
    floor_p99 = (floor.get("jitter_us") or {}).get("p99")
    over = None if jd["p99"] is None or floor_p99 is None else jd["p99"] - floor_p99
    overrun_rate = tally.overruns / tally.n if tally.n else None
    floor_rate = floor.get("missed_deadline_rate")
    leg_reports = ((status or {}).get("estimator") or {}).get("legs") or {}
    fallbacks = fallbacks_by_cause(leg_reports)
    checks = {
        "no_crash": not crashes,
        "safety_accounted": not unexplained,
        "jitter_over_floor_ok": fifo and over is not None and over <= TARGETS["jitter_over_floor_p99_us"],
        "overruns_ok": fifo and overrun_rate is not None and floor_rate is not None
                       and overrun_rate <= floor_rate + TARGETS["overrun_rate_over_floor"],
        "no_budget_fallbacks": not any(c in fallbacks for c in ("budget", "hard_limit")),
    }
    return {
        "schema": SCHEMA,
        "minutes": minutes,
        "faults": faults,
        "walk": {"vx": vx if status else None, "yaw_rate": YAW_RATE},
        "ticks": {"received": int(tally.n), "daemon": ticks_daemon,
                  "stale_samples": tally.stale_samples, "lost_samples": tally.lost_samples,
                  "by_lifecycle": tally.lifecycles},
        "loop": {"fifo": fifo, "jitter_us": jd, "late_us": _distribution(tally.late_us[: tally.n]),
                 "overruns": tally.overruns, "skipped": tally.skipped,
                 "max_consecutive_overruns": (status or {}).get("loop", {}).get("max_consecutive_overruns"),
                 # where the tick's time went: the servo reads are the part that overruns
                 "phase_us": {k: _distribution(col[: tally.n]) for k, col in tally.phase_us.items()},
                 "control_cpu_us": _distribution(tally.cpu_us[: tally.n]),
                 "host_floor": floor, "jitter_over_floor_p99_us": over,
                 "overrun_rate": overrun_rate, "floor_missed_deadline_rate": floor_rate},
        "estimator_fallbacks": fallbacks,
        # CPU per leg update (the guard's clock) beside the host's own tail of that clock: a fixed
        # workload timed the same way in the floor windows before and after
        "estimator": {"name": ((status or {}).get("estimator") or {}).get("name"),
                      "update_us": (status or {}).get("estimator_update_us"),
                      "fallback_reasons": {leg: r["fallback"]["reason"] for leg, r in leg_reports.items()
                                           if r.get("fallback")},
                      "host_fixed_work_cpu_us": {w: floor[w].get("fixed_work_cpu_us") for w in ("before", "after")}},
        "events": by_name,
        "safety_actions": {"count": len(actions), "by_action": by_action, "list": actions},
        "unexplained_stops": unexplained,
        "restands": max(0, stands - 1),
        "crashes": crashes,
        "exit": {"scarabd": daemon_exit, "emulate": emu_exit},
        "targets": TARGETS,
        "checks": checks,
        # The timing targets hold for SCHED_FIFO only: without it there is no verdict on them
        # ("not judged"), the rest still counts.
        "verdict": ("pass" if all(checks.values()) else
                    "not judged (no SCHED_FIFO)" if not fifo and all(
                        v for k, v in checks.items() if k not in ("jitter_over_floor_ok", "overruns_ok"))
                    else "fail"),
        "machine": {**machine_info(), "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg())},
        "logs": {"scarabd": str(daemon_log), "emulate": str(emu_log)},
    }


def _terminate(proc: subprocess.Popen | None, timeout: float) -> int | None:
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
            return -9
    return proc.returncode


def format_summary(r: dict) -> str:
    j = r["loop"]["jitter_us"]
    f = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    rd = r["loop"].get("phase_us", {}).get("read", {})
    fl = (r["loop"].get("host_floor") or {}).get("jitter_us", {})
    return (f"soak {r['minutes']:g} min, faults {r['faults']}: {r['ticks']['received']} ticks, jitter "
            f"p50/p99/p99.9/max {f(j['p50'])}/{f(j['p99'])}/{f(j['p999'])}/{f(j['max'])} us "
            f"(adjacent floor p99 {f(fl.get('p99'))}), read phase p50/p99 {f(rd.get('p50'))}/{f(rd.get('p99'))} us "
            f"(fifo {'on' if r['loop']['fifo'] else 'off'}), overruns {r['loop']['overruns']}, "
            f"safety actions {r['safety_actions']['count']} {r['safety_actions']['by_action']}, "
            f"unexplained stops {len(r['unexplained_stops'])}, crashes {len(r['crashes'])}, "
            f"estimator fallbacks {r['estimator_fallbacks'] or 'none'}: {r['verdict']}")
