"""The host's own timing floor for `scarab bench loop`: a bare deadline sleeper.

One thread in a fresh interpreter that does nothing but sleep to absolute 10 ms deadlines
(the daemon's `DeadlineSleeper`, SCHED_FIFO at the loop's priority when asked), measured the
same way as the daemon's control thread. Run before and after each daemon run of the bench,
under the same load, it says how much of the daemon's jitter and how many of its overruns the
host (hypervisor, kernel, the other vCPU) causes by itself: the daemon cannot do better than
this, and the difference is ours.

    python -m lab.bench.floor SECONDS {fifo|other} [SPIN_US] [cpu]   -> one JSON object on stdout

It sleeps as the daemon's control thread does (`DeadlineSleeper` with the daemon's spin margin,
`[realtime] spin_us`), so the floor is what a loop doing no work at all would achieve.

With `cpu` (the soak's floor), each tick also times a fixed pure-Python workload six times, as
the estimator's six leg updates are timed, on the thread's CPU clock: the host's own tail of
that clock (time stolen from the vCPU and interrupts are charged to the running thread), which
the estimator's update cost is judged beside.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from scarabd.clock import PERIOD_NS, DeadlineSleeper, make_realtime
from scarabd.telemetry import distribution


CPU_CALLS_PER_TICK = 6  # as the estimator's leg updates
CPU_HARD_NS = 2_000_000  # the estimator guard's default hard limit


def fixed_work() -> float:
    """Some tens of us of pure Python: the same instructions every call."""
    s = 0.0
    for i in range(400):
        s += i * 0.5
    return s


def measure(seconds: float, fifo: bool, priority: int = 45, spin_us: int = 0, cpu: bool = False) -> dict:
    rt = make_realtime(fifo, priority)
    n = max(2, int(seconds * 1e9 / PERIOD_NS))
    wakes = np.zeros(n, dtype=np.int64)
    work_ns = np.zeros(n * CPU_CALLS_PER_TICK if cpu else 0, dtype=np.int64)
    clock = time.thread_time_ns
    sleeper = DeadlineSleeper(spin_us * 1000)  # the daemon's own way to wait (its spin margin)
    deadline = time.monotonic_ns() + PERIOD_NS
    for i in range(n):
        sleeper.sleep_until(deadline + i * PERIOD_NS)
        wakes[i] = time.monotonic_ns()
        for j in range(CPU_CALLS_PER_TICK if cpu else 0):
            c0 = clock()
            fixed_work()
            work_ns[i * CPU_CALLS_PER_TICK + j] = clock() - c0
    late = wakes - (deadline + np.arange(n) * PERIOD_NS)
    out = {"seconds": seconds, "fifo": rt.fifo, "reason": rt.reason, "ticks": n, "spin_us": spin_us,
           "jitter_us": distribution(np.abs(np.diff(wakes) - PERIOD_NS)), "late_us": distribution(late),
           "missed_deadlines": missed_deadlines(late)}
    if cpu:
        out["fixed_work_cpu_us"] = {**distribution(work_ns), "hard_limit_us": CPU_HARD_NS / 1e3,
                                    "over_hard_limit": int(np.count_nonzero(work_ns > CPU_HARD_NS))}
    return out


def missed_deadlines(late_ns: np.ndarray) -> int:
    """Wake-ups after the next deadline had passed: the ticks a loop doing no work at all would
    have overrun, the host's own share of the daemon's overruns."""
    return int(np.count_nonzero(late_ns >= PERIOD_NS))


def run_floor(seconds: float, fifo: bool, spin_us: int = 0, cpu: bool = False) -> dict:
    """`measure` in a child interpreter (nothing else in its process, as a floor must be)."""
    import subprocess

    out = subprocess.run([sys.executable, "-m", "lab.bench.floor", str(seconds), "fifo" if fifo else "other",
                          str(int(spin_us))] + (["cpu"] if cpu else []),
                         capture_output=True, text=True, timeout=seconds + 60)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout)


if __name__ == "__main__":
    print(json.dumps(measure(float(sys.argv[1]), sys.argv[2] == "fifo",
                             spin_us=int(sys.argv[3]) if len(sys.argv) > 3 else 0, cpu="cpu" in sys.argv[4:])))
