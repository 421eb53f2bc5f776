"""`scarab bench loop`: how well the daemon holds its 10 ms tick (`scarab-bench-loop/2`).

Each run is the real daemon in-process (control thread, asyncio side, ZeroMQ sockets on
temporary ipc endpoints, telemetry published every tick) driving the emulator world: the robot
stands up, then walks (forward and turning, the deadman refreshed as a client would) for
`seconds`, and only the walking window is measured. The matrix is SCHED_FIFO on/off x idle /
one core kept busy by a separate `while True: pass` process. Each configuration interleaves the
host's floor (lab.bench.floor) with the daemon runs, floor, run, floor, ..., and the verdict is
the daemon against the floor beside it, because this host's own floor moves 50x within minutes.
`emulators` picks where the world steps: "own" (its own process, the daemon's default) and/or
"in" (in-process, on the control thread); with both, each pair runs both, in alternating order,
so the two see the same host.

Metrics (microseconds): jitter = |wake-to-wake interval - 10 ms| over consecutive ticks;
late = wake-up - deadline; per-phase wall time (read, control, write, world = stepping the
MuJoCo world, post = the telemetry hand-off); controller CPU = thread CPU time of the
controller step (gait + estimator + IK); overruns = ticks that ran past the next deadline;
control thread CPU = all of the control thread's CPU time per tick (the world's step too when it
runs in-process); process CPU = the daemon process's, all threads, per tick; estimator updates =
each leg's update cost (UpdateCost) at the end of the run.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

SCHEMA = "scarab-bench-loop/2"
# Judged against the host, not in absolute terms: its own floor moves 50x within minutes here.
TARGETS = {"jitter_over_floor_p99_us": 100.0, "overrun_rate_over_floor": 0.001}
MIN_PAIRS = 3


def _busy_process() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


async def _drive(daemon, task, seconds: float, out: dict, attach=None) -> None:
    from gait.controller import RobotState
    from scarabd.estimator_slots import EstimatorSlots

    while not (hasattr(daemon, "loop") and daemon.loop.started.is_set()):
        if task.done():
            return
        await asyncio.sleep(0.01)
    loop, sup = daemon.loop, daemon.sup
    loop.submit("stand", {}, time.monotonic_ns())
    while sup.ctl.state is not RobotState.STANDING:
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)
    # a companion on the telemetry for the measured window (lab.bench.view: a live view)
    attached = None if attach is None else attach(daemon.cfg.telemetry_endpoint)
    if attached is not None:
        await asyncio.to_thread(attached.__enter__)
    lim = daemon.rules.limits
    walk = {"vx": 0.7 * lim.vx, "vy": 0.0, "yaw_rate": 0.3 * lim.yaw_rate}
    st = loop.stats
    thread_clock = time.pthread_getcpuclockid(loop._thread.ident)
    start, overruns0, skipped0 = st.count, st.overruns, st.skipped
    cpu0, proc0 = time.clock_gettime_ns(thread_clock), _process_cpu_ns()
    pose0 = daemon.hal.pose()
    end_t = time.monotonic() + seconds
    while time.monotonic() < end_t:
        loop.submit("walk", walk, time.monotonic_ns())  # as a client would, every 100 ms
        await asyncio.sleep(0.1)
    end = st.count
    if attached is not None:
        await asyncio.to_thread(attached.__exit__, None, None, None)
        out["view"] = attached.result()
    cpu1, proc1 = time.clock_gettime_ns(thread_clock), _process_cpu_ns()
    pose1 = daemon.hal.pose()
    out.update(st.summary(start, end))
    ticks = max(1, end - start)
    out["control_thread_cpu_us_per_tick"] = (cpu1 - cpu0) / 1e3 / ticks
    out["process_cpu_us_per_tick"] = (proc1 - proc0) / 1e3 / ticks
    out["overruns"] = st.overruns - overruns0
    out["skipped"] = st.skipped - skipped0
    out["max_consecutive_overruns"] = st.max_consecutive
    if pose0 and pose1:
        out["walked_m"] = float(((pose1[1] - pose0[1]) ** 2 + (pose1[2] - pose0[2]) ** 2) ** 0.5)
        out["turned_rad"] = pose1[4] - pose0[4]
    out["robot_state_at_end"] = sup.ctl.state.value
    slots = sup.ctl.estimator
    out["estimator_fallbacks"] = fallbacks_by_cause(slots.leg_report() if isinstance(slots, EstimatorSlots) else {})
    out["estimator_update_us"] = slots.update_cost() if isinstance(slots, EstimatorSlots) else {}
    out["late_world_steps"] = getattr(daemon.hal, "late_steps", None)
    daemon._stop.set()  # the normal shutdown: sit down, torque off


def _process_cpu_ns() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return round((r.ru_utime + r.ru_stime) * 1e9)


def fallbacks_by_cause(legs: dict) -> dict:
    """{cause: [legs]} of the legs on the threshold estimator, from a per-leg report
    (`EstimatorSlots.leg_report()`, or the `estimator.legs` of a status): a fallback for
    budget is the loop's cost showing."""
    out: dict = {}
    for leg, r in legs.items():
        if r.get("fallback"):
            out.setdefault(r["fallback"]["cause"], []).append(leg)
    return out


def bench_loop(seconds: float, fifo: bool | None, hal: str = "emulator", spin_us: int | None = None,
               emulator: str = "own", attach=None) -> dict:
    """One daemon run: `seconds` of walking; fifo True/False/None (= try); emulator "own" (the
    world in its own process) or "in" (in-process). The caller keeps a core busy for the
    `load` configurations (`run_config`). attach(telemetry_endpoint): a context manager
    entered around the measured window, its result() recorded as "view"."""
    from scarabd.config import DaemonConfig
    from scarabd.daemon import Daemon
    from scarabd.logging_setup import configure_logging

    configure_logging("error")  # the bench reports overruns itself
    out: dict = {"fifo_requested": fifo, "seconds": seconds, "hal": hal,
                 "emulator": emulator if hal == "emulator" else None}
    with tempfile.TemporaryDirectory(prefix="scarab-bench-") as tmp:
        base = DaemonConfig() if spin_us is None else replace(DaemonConfig(), spin_us=spin_us)
        out["spin_us"] = base.spin_us
        cfg = replace(base, hal=hal, fifo=fifo, emulator_process=emulator == "own",
                      command_endpoint=f"ipc://{tmp}/c.ipc", telemetry_endpoint=f"ipc://{tmp}/t.ipc").check()
        daemon = Daemon(cfg, stats_capacity=int(seconds * 100) + 2000)

        async def main():
            task = asyncio.get_running_loop().create_task(daemon.run())
            await _drive(daemon, task, seconds, out, attach)
            return await task

        code = asyncio.run(main())
    rt = daemon.loop.rt
    out["fifo"] = bool(rt and rt.fifo)
    out["realtime"] = rt.as_dict() if rt else None
    out["exit_code"] = code
    return out


def run_config(fifo: bool, load: bool, pairs: int, seconds: float, floor_seconds: float,
               progress=None, hal: str = "emulator", emulators: tuple[str, ...] = ("own",)) -> list[dict]:
    """floor, daemon, floor, daemon, ..., floor under one configuration (`pairs` daemon runs
    per emulator, each between two floor windows; with several emulators each pair runs them
    all, the order turned by one each pair): each run carries the floors measured right before
    and right after it, so a slow spell of the host shows in the floor beside the run it hit."""
    from lab.bench.floor import run_floor
    from scarabd.config import DaemonConfig

    spin_us = DaemonConfig().spin_us  # the floor waits as the daemon's loop does
    busy = _busy_process() if load else None
    runs: list[dict] = []
    try:
        floors = [run_floor(floor_seconds, fifo, spin_us)]
        for i in range(pairs):
            for emulator in emulators[i % len(emulators):] + emulators[:i % len(emulators)]:
                if progress:
                    progress(f"fifo={'on' if fifo else 'off'} load={'busy' if load else 'idle'} "
                             f"emulator={emulator}: run {i + 1}/{pairs}")
                run = bench_loop(seconds, fifo=fifo, hal=hal, emulator=emulator)
                floors.append(run_floor(floor_seconds, fifo, spin_us))
                run.update(load="one busy process" if load else "idle", pair=i + 1,
                           floor_before=floors[-2], floor_after=floors[-1])
                run["host_floor"] = adjacent_floor(floors[-2], floors[-1])
                runs.append(run)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return runs


def adjacent_floor(before: dict, after: dict) -> dict:
    """The floor a run is judged against: the mean of the windows before and after it (jitter
    quantiles, and missed deadlines as a fraction of the floor's ticks)."""
    windows = [w for w in (before, after) if "jitter_us" in w]
    if not windows:
        return {"error": "; ".join(w.get("error", "no floor") for w in (before, after))}

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return sum(vals) / len(vals) if vals else None

    return {"windows": len(windows),
            "jitter_us": {q: mean([w["jitter_us"][q] for w in windows]) for q in ("p50", "p99", "max")},
            "missed_deadline_rate": mean([w["missed_deadlines"] / w["ticks"] for w in windows
                                          if w.get("ticks")])}


def machine_info() -> dict:
    def read(path):
        try:
            with open(path) as f:
                return f.read().strip()
        except OSError:
            return None

    cpu = None
    for line in (read("/proc/cpuinfo") or "").splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    import mujoco
    import numpy
    import zmq

    u = platform.uname()
    return {
        "hostname": u.node, "kernel": u.release, "kernel_version": u.version, "machine": u.machine,
        "cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(),
        "numpy": numpy.__version__, "mujoco": mujoco.__version__, "pyzmq": zmq.__version__,
        "libzmq": zmq.zmq_version(), "sched_rt_runtime_us": read("/proc/sys/kernel/sched_rt_runtime_us"),
        "preempt": read("/sys/kernel/debug/sched/preempt"), "uid": os.getuid(),
    }


def _config_key(r: dict) -> str:
    """fifo_on_idle ...; runs with the world in-process get `_in_process` after it."""
    key = f"fifo_{'on' if r.get('fifo') else 'off'}_{'load' if r['load'] != 'idle' else 'idle'}"
    return key + ("_in_process" if r.get("emulator") == "in" else "")


def relative(r: dict) -> dict:
    """One run against its adjacent floor: jitter quantiles over the floor's, and overruns as
    a fraction of ticks beside the floor's own missed deadlines."""
    floor = r.get("host_floor", {})
    out = {"jitter_over_floor_us": {q: _minus(_get(r, ("jitter_us", q)), _get(floor, ("jitter_us", q)))
                                    for q in ("p50", "p99")},
           "overrun_rate": r["overruns"] / r["ticks"] if r.get("ticks") else None,
           "floor_missed_deadline_rate": floor.get("missed_deadline_rate")}
    return out


def _minus(a, b):
    return None if a is None or b is None else a - b


def summarize(runs: list[dict]) -> dict:
    """Per configuration, the median over its runs of each statistic and of each run's
    difference to its own adjacent floor (and the worst run), so one run disturbed by the host
    does not decide the verdict, and none hides either."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        if "jitter_us" in r:
            groups.setdefault(_config_key(r), []).append({**r, "relative": relative(r)})
    out = {}
    for key, rs in groups.items():
        def med(path):
            return _median([_get(r, path) for r in rs])

        def worst(path):
            vals = [v for v in (_get(r, path) for r in rs) if v is not None]
            return max(vals) if vals else None

        fallbacks: dict = {}
        for r in rs:
            for cause, legs in r.get("estimator_fallbacks", {}).items():
                fallbacks[cause] = fallbacks.get(cause, 0) + len(legs)
        out[key] = {
            "runs": len(rs),
            "median": {
                "jitter_us": {q: med(("jitter_us", q)) for q in ("p50", "p99", "p999", "max")},
                "overruns": med(("overruns",)),
                "control_cpu_us": {q: med(("control_cpu_us", q)) for q in ("p50", "p99", "p999", "max")},
                "host_floor_jitter_us": {q: med(("host_floor", "jitter_us", q)) for q in ("p50", "p99", "max")},
                "jitter_over_floor_us": {q: med(("relative", "jitter_over_floor_us", q)) for q in ("p50", "p99")},
                "overrun_rate": med(("relative", "overrun_rate")),
                "floor_missed_deadline_rate": med(("relative", "floor_missed_deadline_rate")),
                "control_thread_cpu_us_per_tick": med(("control_thread_cpu_us_per_tick",)),
                "process_cpu_us_per_tick": med(("process_cpu_us_per_tick",)),
                "phase_p99_us": {p: med(("phase_us", p, "p99")) for p in ("read", "world")},
                "estimator_update_p99_us": _median([_worst_leg(r, "p99_us") for r in rs]),
            },
            "worst": {"jitter_p99_us": worst(("jitter_us", "p99")), "overruns": worst(("overruns",)),
                      "jitter_over_floor_p99_us": worst(("relative", "jitter_over_floor_us", "p99")),
                      "control_cpu_max_us": worst(("control_cpu_us", "max"))},
            "estimator_fallbacks": fallbacks,  # legs in fallback at the end of its runs, summed
        }
    return out


def _worst_leg(r: dict, stat: str):
    """The largest `stat` of a run's per-leg estimator update costs, or None."""
    vals = [c[stat] for c in (r.get("estimator_update_us") or {}).values() if c]
    return max(vals) if vals else None


def _median(vals):
    import statistics

    vals = [v for v in vals if v is not None]
    return statistics.median(vals) if vals else None


def _get(d: dict, path: tuple):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def verdict(summary: dict) -> dict:
    """The SCHED_FIFO configurations against their host: jitter p99 within the adjacent floor's
    + 100 us, overruns no more than the floor's own missed deadlines + 0.1 % of ticks (medians
    over the runs), and no estimator fallback for budget. Fewer than MIN_PAIRS runs: provisional."""
    out = {}
    for key, s in summary.items():
        if not key.startswith("fifo_on"):
            continue
        m = s["median"]
        over, rate, floor_rate = m["jitter_over_floor_us"]["p99"], m["overrun_rate"], m["floor_missed_deadline_rate"]
        out[key] = {
            "jitter_over_floor_ok": over is not None and over <= TARGETS["jitter_over_floor_p99_us"],
            "overruns_ok": rate is not None and floor_rate is not None
                           and rate <= floor_rate + TARGETS["overrun_rate_over_floor"],
            "no_budget_fallbacks": not any(c in s["estimator_fallbacks"] for c in ("budget", "hard_limit")),
            "provisional": s["runs"] < MIN_PAIRS,
        }
    return out


def markdown_table(result: dict) -> str:
    """The README's table of a `scarab-bench-loop/2` result: per configuration the medians over
    its runs, each next to the floor measured beside it, and the verdict."""
    def us(v):
        return "-" if v is None else f"{v:.0f}"

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f} %"

    rows = ["| configuration | runs | jitter p99 | adjacent floor p99 | over floor | overruns | floor missed "
            "| controller CPU p50 / p99 / max | budget fallbacks | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in result["summary"].items():
        m, v = s["median"], result["verdict"].get(key)
        cpu = m["control_cpu_us"]
        over = m["jitter_over_floor_us"]["p99"]
        fallbacks = sum(n for c, n in s["estimator_fallbacks"].items() if c in ("budget", "hard_limit"))
        judged = "-" if v is None else ("pass" if all(v[k] for k in v if k != "provisional") else "FAIL") + (
            " (provisional)" if v and v["provisional"] else "")
        rows.append(f"| {key.replace('_', ' ')} | {s['runs']} | {us(m['jitter_us']['p99'])} us "
                    f"| {us(m['host_floor_jitter_us']['p99'])} us | {'-' if over is None else f'{over:+.0f}'} us "
                    f"| {pct(m['overrun_rate'])} | {pct(m['floor_missed_deadline_rate'])} "
                    f"| {us(cpu['p50'])} / {us(cpu['p99'])} / {us(cpu['max'])} us | {fallbacks} | {judged} |")
    load = " → ".join("/".join(f"{x:.1f}" for x in result[k]) for k in ("load_before", "load_after") if result.get(k))
    rows.append("")
    rows.append(f"Medians over {result.get('pairs')} runs of {result.get('seconds_per_run'):g} s per configuration, "
                f"each between floor windows of {result.get('host_floor_seconds_per_run'):g} s; "
                f"{result['machine'].get('cpus')} CPUs ({result['machine'].get('cpu')}), load average {load}.")
    return "\n".join(rows) + "\n"


CONFIGS = {"fifo_off_idle": (False, False), "fifo_off_load": (False, True),
           "fifo_on_idle": (True, False), "fifo_on_load": (True, True)}
EMULATORS = ("own", "in")  # the world in its own process (the daemon's default), in-process


def default_floor_seconds(seconds: float) -> float:
    """Each floor window: a third of a run, at most 20 s."""
    return min(20.0, seconds / 3.0)


def run_all(seconds: float = 60.0, progress=None, pairs: int = MIN_PAIRS, floor_seconds: float | None = None,
            configs: tuple[str, ...] = tuple(CONFIGS), emulators: tuple[str, ...] = ("own",)) -> dict:
    """Each configuration (SCHED_FIFO off/on x idle/one busy core) as floor, daemon, floor, ...
    with `pairs` daemon runs (per emulator: EMULATORS) of `seconds` of walking and floor
    windows of `floor_seconds` (default: a third of a run, at most 20 s) between them."""
    if floor_seconds is None:
        floor_seconds = default_floor_seconds(seconds)
    load_before = os.getloadavg()
    runs = []
    for key in configs:
        fifo, load = CONFIGS[key]
        runs += run_config(fifo, load, pairs, seconds, floor_seconds, progress, emulators=emulators)
    summary = summarize(runs)
    return {"schema": SCHEMA, "machine": machine_info(), "seconds_per_run": seconds, "pairs": pairs,
            "emulators": list(emulators),
            "host_floor_seconds_per_run": floor_seconds, "load_before": load_before, "load_after": os.getloadavg(),
            "targets": TARGETS, "runs": runs, "summary": summary, "verdict": verdict(summary)}


def format_row(r: dict) -> str:
    j, late, cpu, ph = r.get("jitter_us", {}), r.get("late_us", {}), r.get("control_cpu_us", {}), r.get("phase_us", {})

    def f(d, k):
        v = d.get(k)
        return "-" if v is None else f"{v:.0f}"

    emulator = {"own": "world own ", "in": "world in  "}.get(r.get("emulator"), "")
    return (f"fifo {'on ' if r.get('fifo') else 'off'} {r['load']:16s} {emulator}jitter p50/p99/p99.9/max "
            f"{f(j, 'p50')}/{f(j, 'p99')}/{f(j, 'p999')}/{f(j, 'max')} us  late p99 {f(late, 'p99')}  "
            f"overruns {r.get('overruns')}  ctl cpu p50/p99/max {f(cpu, 'p50')}/{f(cpu, 'p99')}/{f(cpu, 'max')}  "
            f"world p50 {f(ph.get('world', {}), 'p50')} us  thread cpu {f(r, 'control_thread_cpu_us_per_tick')} "
            f"us/tick  adjacent floor jitter p99 "
            f"{f(r.get('host_floor', {}).get('jitter_us', {}), 'p99')} us, missed "
            f"{100 * (r.get('host_floor', {}).get('missed_deadline_rate') or 0):.2f} %")


def main(argv=None) -> int:
    from scarabd.cliutil import write_json_atomic

    p = argparse.ArgumentParser(prog="python -m lab.bench.loop")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--pairs", type=int, default=MIN_PAIRS)
    p.add_argument("--floor-seconds", type=float, default=None)
    p.add_argument("--config", action="append", choices=tuple(CONFIGS))
    p.add_argument("--emulator", action="append", choices=EMULATORS)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    result = run_all(args.seconds, progress=lambda s: print(f"bench loop: {s}", file=sys.stderr, flush=True),
                     pairs=args.pairs, floor_seconds=args.floor_seconds, configs=tuple(args.config or CONFIGS),
                     emulators=tuple(args.emulator or ("own",)))
    for r in result["runs"]:
        print(format_row(r))
    if args.json:
        write_json_atomic(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
