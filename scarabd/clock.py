"""The control thread's clock: absolute deadlines, a precise sleep, real-time scheduling.

Why not asyncio or a relative sleep: the event loop's timers round to whole milliseconds (p99
~2 ms late on these machines), and `sleep(deadline - now)` comes out long whenever the thread
is preempted between computing the difference and sleeping. `clock_nanosleep(TIMER_ABSTIME)`
on CLOCK_MONOTONIC has neither problem (realtime-daemon.md sections 1.4, 1.5). The stdlib has
no binding for it, so it is called through ctypes (which releases the GIL while it sleeps).
"""
from __future__ import annotations

import ctypes
import errno
import os
import time
from dataclasses import dataclass

PERIOD_NS = 10_000_000  # the 10 ms control tick

CLOCK_MONOTONIC = 1  # Linux <time.h>; time.monotonic_ns() reads the same clock
TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:  # pragma: no cover - not Linux
        return None


_LIBC = _libc()
_CLOCK_NANOSLEEP = getattr(_LIBC, "clock_nanosleep", None)
if _CLOCK_NANOSLEEP is not None:
    _CLOCK_NANOSLEEP.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    _CLOCK_NANOSLEEP.restype = ctypes.c_int


class DeadlineSleeper:
    """Sleeps until an absolute CLOCK_MONOTONIC time. One per thread: it reuses its timespec,
    so a tick allocates nothing here.

    With `spin_ns`, it sleeps until `spin_ns` before the deadline and spins the rest with the
    GIL held. Two delays fall into that margin instead of into the tick: the wake-up itself
    (a vCPU the hypervisor halted, ~tens to hundreds of us late on these VMs) and taking the
    GIL back from whichever thread holds it (the switch interval). The cost is up to `spin_ns`
    of CPU per tick, and the asyncio thread may wait that long for the GIL.
    """

    def __init__(self, spin_ns: int = 0):
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)
        self.precise = _CLOCK_NANOSLEEP is not None
        self.spin_ns = max(0, int(spin_ns))

    def sleep_until(self, deadline_ns: int) -> None:
        """Returns at `deadline_ns` or later, never before."""
        if self.spin_ns:
            self._sleep(deadline_ns - self.spin_ns)
            clock = time.monotonic_ns
            while clock() < deadline_ns:
                pass
            return
        self._sleep(deadline_ns)

    def _sleep(self, deadline_ns: int) -> None:
        if not self.precise:  # pragma: no cover - fallback off Linux
            delay = deadline_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            return
        self._ts.tv_sec, self._ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        # Returns the error number itself (not -1/errno). With an absolute deadline a signal
        # interruption is simply retried: the deadline does not move.
        while _CLOCK_NANOSLEEP(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None) == errno.EINTR:
            pass


def next_deadline(deadline_ns: int, now_ns: int, period_ns: int = PERIOD_NS) -> tuple[int, int]:
    """The deadline after `deadline_ns`, given the tick ended at `now_ns`.

    Returns (next deadline, periods skipped). A tick that ran past the next deadline does not
    cause ticks back to back: every deadline already in the past is skipped and counted.
    """
    nxt = deadline_ns + period_ns
    if now_ns < nxt:
        return nxt, 0
    skipped = (now_ns - nxt) // period_ns + 1
    return nxt + skipped * period_ns, skipped


@dataclass(frozen=True)
class RealtimeStatus:
    fifo: bool  # SCHED_FIFO obtained for the calling thread
    priority: int
    cpu: int | None  # pinned CPU, or None
    timer_slack_ns: int | None
    mlocked: bool
    reason: str | None  # why FIFO (or pinning, or mlock) was not obtained; None when all went well

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def share_fifo(thread_ids, priority: int) -> tuple[int, str | None]:
    """Give other threads (by native ID) SCHED_FIFO at `priority`: the servo-bus threads the
    control loop waits on every tick must not queue behind ordinary work. (count raised, error)."""
    raised, errors = 0, []
    for tid in thread_ids:
        if tid is None:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            raised += 1
        except (PermissionError, OSError) as exc:
            errors.append(f"thread {tid}: {exc}")
    return raised, "; ".join(errors) or None


def set_timer_slack(ns: int) -> bool:
    """Per-thread timer slack (Linux default 50 us, ignored under SCHED_FIFO)."""
    if _LIBC is None:
        return False
    return _LIBC.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0


def lock_memory() -> str | None:
    """mlockall(CURRENT|FUTURE); returns an error text or None. Costs ~3x RSS (reference 1.3)."""
    if _LIBC is None or _LIBC.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return f"mlockall: {os.strerror(ctypes.get_errno())}"
    return None


def make_realtime(
    fifo: bool | None, priority: int, cpu: int | None = None, timer_slack_ns: int = 1000,
    mlock: bool = False,
) -> RealtimeStatus:
    """Raise the *calling thread* (not the process) to SCHED_FIFO, as far as allowed.

    fifo: True = try, False = do not try, None = try (the default policy). Never raises: a
    refused request (no CAP_SYS_NICE/RLIMIT_RTPRIO, RT group scheduling) means a degraded run,
    reported in the returned status.
    """
    reasons = []
    slack = timer_slack_ns if set_timer_slack(timer_slack_ns) else None
    got_fifo = False
    if fifo is False:
        reasons.append("SCHED_FIFO not requested")
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0 = this thread
            got_fifo = True
        except (PermissionError, OSError, AttributeError) as exc:
            reasons.append(f"SCHED_FIFO refused: {exc}")
    pinned = None
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            pinned = cpu
        except (OSError, ValueError) as exc:
            reasons.append(f"cannot pin to CPU {cpu}: {exc}")
    locked = False
    if mlock:
        err = lock_memory()
        locked = err is None
        if err:
            reasons.append(err)
    return RealtimeStatus(got_fifo, priority if got_fifo else 0, pinned, slack, locked,
                          "; ".join(reasons) or None)
