"""The control thread's events as log lines, at the level each deserves.

A real-time start that degrades is the one warning of such a run; overruns log at most one
line a second (a storm would drown the log); stops, safety actions and estimator fallbacks are
warnings; a lifecycle change to ERROR is an error. Everything else is info.
"""
from __future__ import annotations

from typing import Callable

from scarabd.lifecycle import Lifecycle

WARNINGS = ("deadman_stop", "overrun_stop", "safety", "estimator_fallback", "estimator_shadow_dropped", "adopted")


class EventLog:
    def __init__(self, log, fifo_requested: bool | None, overruns: Callable[[], int],
                 on_lifecycle: Callable[[str], None]):
        self.log = log
        self.fifo_requested = fifo_requested  # the config's fifo: True required, False off, None try
        self.overruns = overruns  # () -> the loop's overrun count so far
        self.on_lifecycle = on_lifecycle  # (new lifecycle) -> None, after its log line
        self._overrun_log_ns = 0

    def __call__(self, t_ns: int, name: str, fields: dict) -> None:
        log = self.log
        if name == "realtime":
            if fields["fifo"]:
                log.info("realtime", **fields)
            elif self.fifo_requested is False:
                log.info("realtime_disabled", **fields)
            else:  # the one warning of a degraded run
                log.warning("rt_unavailable", **fields)
        elif name == "overrun":
            if t_ns - self._overrun_log_ns > 1_000_000_000:  # at most one line a second
                self._overrun_log_ns = t_ns
                log.warning("overrun", total=self.overruns(), **fields)
        elif name in WARNINGS:
            log.warning(name, **fields)
        elif name == "lifecycle" and fields["new"] == Lifecycle.ERROR.value:
            log.error("lifecycle", **fields)
        else:
            log.info(name, **fields)
        if name == "lifecycle":
            self.on_lifecycle(fields["new"])
