"""`scarab bench loop`: how well the daemon holds its 10 ms tick (`scarab-bench-loop/1`).

Each run is the real daemon in-process (control thread, asyncio side, ZeroMQ sockets on
temporary ipc endpoints, telemetry published every tick) driving the emulator world: the robot
stands up, then walks (forward and turning, the deadman refreshed as a client would) for
`seconds`, and only the walking window is measured. The matrix is SCHED_FIFO on/off x idle /
one core kept busy by a separate `while True: pass` process.

Metrics (microseconds): jitter = |wake-to-wake interval - 10 ms| over consecutive ticks;
late = wake-up - deadline; per-phase wall time (read, control, write, world = stepping the
MuJoCo world, post = the telemetry hand-off); controller CPU = thread CPU time of the
controller step (gait + estimator + IK); overruns = ticks that ran past the next deadline.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

SCHEMA = "scarab-bench-loop/1"
TARGETS = {"fifo_jitter_p99_us": 200.0, "fifo_overruns": 0, "controller_cpu_max_us": 1000.0}


def _busy_process() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


async def _drive(daemon, task, seconds: float, out: dict) -> None:
    from gait.controller import RobotState

    while not (hasattr(daemon, "loop") and daemon.loop.started.is_set()):
        if task.done():
            return
        await asyncio.sleep(0.01)
    loop, sup = daemon.loop, daemon.sup
    loop.submit("stand", {}, time.monotonic_ns())
    while sup.ctl.state is not RobotState.STANDING:
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)
    lim = daemon.rules.limits
    walk = {"vx": 0.7 * lim.vx, "vy": 0.0, "yaw_rate": 0.3 * lim.yaw_rate}
    st = loop.stats
    start, overruns0, skipped0 = st.count, st.overruns, st.skipped
    pose0 = daemon.hal.pose()
    end_t = time.monotonic() + seconds
    while time.monotonic() < end_t:
        loop.submit("walk", walk, time.monotonic_ns())  # as a client would, every 100 ms
        await asyncio.sleep(0.1)
    end = st.count
    pose1 = daemon.hal.pose()
    out.update(st.summary(start, end))
    out["overruns"] = st.overruns - overruns0
    out["skipped"] = st.skipped - skipped0
    out["max_consecutive_overruns"] = st.max_consecutive
    if pose0 and pose1:
        out["walked_m"] = float(((pose1[1] - pose0[1]) ** 2 + (pose1[2] - pose0[2]) ** 2) ** 0.5)
        out["turned_rad"] = pose1[4] - pose0[4]
    out["robot_state_at_end"] = sup.ctl.state.value
    daemon._stop.set()  # the normal shutdown: sit down, torque off


def bench_loop(seconds: float, fifo: bool | None, load: bool, hal: str = "emulator",
               floor_seconds: float = 0.0, spin_us: int | None = None) -> dict:
    """One run: `seconds` of walking; fifo True/False/None (= try); load = one busy core.
    With `floor_seconds`, the host's floor (`bench_floor`) is measured first under the same
    load and scheduling, and reported beside the daemon's numbers."""
    from lab.bench.floor import run_floor
    from scarabd.config import DaemonConfig
    from scarabd.daemon import Daemon
    from scarabd.logging_setup import configure_logging

    configure_logging("error")  # the bench reports overruns itself
    busy = _busy_process() if load else None
    out: dict = {"fifo_requested": fifo, "load": "one busy process" if load else "idle",
                 "seconds": seconds, "hal": hal}
    try:
        if floor_seconds > 0:
            out["host_floor"] = run_floor(floor_seconds, fifo is not False)
        with tempfile.TemporaryDirectory(prefix="scarab-bench-") as tmp:
            base = DaemonConfig() if spin_us is None else replace(DaemonConfig(), spin_us=spin_us)
            out["spin_us"] = base.spin_us
            cfg = replace(base, hal=hal, fifo=fifo,
                          command_endpoint=f"ipc://{tmp}/c.ipc", telemetry_endpoint=f"ipc://{tmp}/t.ipc").check()
            daemon = Daemon(cfg, stats_capacity=int(seconds * 100) + 2000)

            async def main():
                task = asyncio.get_running_loop().create_task(daemon.run())
                await _drive(daemon, task, seconds, out)
                return await task

            code = asyncio.run(main())
        rt = daemon.loop.rt
        out["fifo"] = bool(rt and rt.fifo)
        out["realtime"] = rt.as_dict() if rt else None
        out["exit_code"] = code
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return out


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


def _over_floor(r: dict, q: str) -> float | None:
    """The daemon's jitter quantile minus the bare sleeper's in the same run and conditions."""
    floor = _get(r, ("host_floor", "jitter_us", q))
    own = _get(r, ("jitter_us", q))
    return None if floor is None or own is None else own - floor


def _config_key(r: dict) -> str:
    return f"fifo_{'on' if r.get('fifo') else 'off'}_{'load' if r['load'] != 'idle' else 'idle'}"


def summarize(runs: list[dict]) -> dict:
    """Per configuration, the median over repeated runs of each statistic (and the worst run),
    so one run disturbed by the host does not decide the verdict, and none hides either."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        if "jitter_us" in r:
            groups.setdefault(_config_key(r), []).append(r)
    out = {}
    for key, rs in groups.items():
        def med(path):
            return _median([_get(r, path) for r in rs])

        def worst(path):
            vals = [v for v in (_get(r, path) for r in rs) if v is not None]
            return max(vals) if vals else None

        out[key] = {
            "runs": len(rs),
            "median": {
                "jitter_us": {q: med(("jitter_us", q)) for q in ("p50", "p99", "p999", "max")},
                "overruns": med(("overruns",)),
                "control_cpu_us": {q: med(("control_cpu_us", q)) for q in ("p50", "p99", "p999", "max")},
                "host_floor_jitter_us": {q: med(("host_floor", "jitter_us", q)) for q in ("p50", "p99", "max")},
                "jitter_over_floor_us": {q: _median([_over_floor(r, q) for r in rs]) for q in ("p50", "p99")},
            },
            "worst": {"jitter_p99_us": worst(("jitter_us", "p99")), "overruns": worst(("overruns",)),
                      "control_cpu_max_us": worst(("control_cpu_us", "max"))},
        }
    return out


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
    """Targets against the per-configuration medians of the SCHED_FIFO runs."""
    out = {}
    for key, s in summary.items():
        if not key.startswith("fifo_on"):
            continue
        m = s["median"]
        p99, cpu = m["jitter_us"]["p99"], m["control_cpu_us"]["max"]
        floor = m.get("host_floor_jitter_us", {}).get("p99")
        out[key] = {
            # the host alone, measured beside the run: when it misses, no daemon can pass here
            "host_floor_jitter_p99_ok": None if floor is None else floor <= TARGETS["fifo_jitter_p99_us"],
            "jitter_p99_ok": p99 is not None and p99 <= TARGETS["fifo_jitter_p99_us"],
            "overruns_ok": m["overruns"] is not None and m["overruns"] <= TARGETS["fifo_overruns"],
            "controller_cpu_ok": cpu is not None and cpu <= TARGETS["controller_cpu_max_us"],
        }
    return out


def run_all(seconds: float = 60.0, progress=None, repeat: int = 1, floor_seconds: float | None = None) -> dict:
    """The matrix: SCHED_FIFO off/on x idle/one busy core, `repeat` times (interleaved, so a
    slow spell of the host spreads over the configurations); each run `seconds` of walking,
    after `floor_seconds` (default: a third of a run, at most 20 s) of the host's floor."""
    if floor_seconds is None:
        floor_seconds = min(20.0, seconds / 3.0)
    runs = []
    for i in range(repeat):
        for fifo in (False, True):
            for load in (False, True):
                if progress:
                    progress(f"run {i + 1}/{repeat}: fifo={'on' if fifo else 'off'} load={'busy' if load else 'idle'}")
                runs.append(bench_loop(seconds, fifo=fifo, load=load, floor_seconds=floor_seconds))
    summary = summarize(runs)
    return {"schema": SCHEMA, "machine": machine_info(), "seconds_per_run": seconds, "repeat": repeat,
            "host_floor_seconds_per_run": floor_seconds,
            "load_before": os.getloadavg(), "targets": TARGETS, "runs": runs, "summary": summary,
            "verdict": verdict(summary)}


def format_row(r: dict) -> str:
    j, late, cpu, ph = r.get("jitter_us", {}), r.get("late_us", {}), r.get("control_cpu_us", {}), r.get("phase_us", {})

    def f(d, k):
        v = d.get(k)
        return "-" if v is None else f"{v:.0f}"

    return (f"fifo {'on ' if r.get('fifo') else 'off'} {r['load']:16s} jitter p50/p99/p99.9/max "
            f"{f(j, 'p50')}/{f(j, 'p99')}/{f(j, 'p999')}/{f(j, 'max')} us  late p99 {f(late, 'p99')}  "
            f"overruns {r.get('overruns')}  ctl cpu p50/p99/max {f(cpu, 'p50')}/{f(cpu, 'p99')}/{f(cpu, 'max')}  "
            f"world p50 {f(ph.get('world', {}), 'p50')} us  host floor jitter p99 "
            f"{f(r.get('host_floor', {}).get('jitter_us', {}), 'p99')} us")


def main(argv=None) -> int:
    from scarabd.cliutil import write_json_atomic

    p = argparse.ArgumentParser(prog="python -m lab.bench.loop")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--floor-seconds", type=float, default=None)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    result = run_all(args.seconds, progress=lambda s: print(f"bench loop: {s}", file=sys.stderr, flush=True),
                     repeat=args.repeat, floor_seconds=args.floor_seconds)
    for r in result["runs"]:
        print(format_row(r))
    if args.json:
        write_json_atomic(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
