"""`scarab bench view`: the control loop with a live Foxglove view attached, against without.

Runs the real daemon in-process as `scarab bench loop` does (lab.bench.loop.bench_loop), in
pairs, without and with a view attached, the order turned each pair so both see the same host:
a `scarabd.view` process on the daemon's telemetry and a Foxglove WebSocket client subscribed
to every per-tick channel, as a user's Foxglove would be. Per run: the loop's jitter, overruns
and controller CPU; with the view, the share of the ticks that reached the client (/joints
carries the tick number) and the messages per channel. The verdict: >= 95 % of ticks delivered
in every attached run, and the attached runs' median overrun rate no more than the median of
the runs without it plus 0.1 % of the ticks (the loop bench's allowance).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

SCHEMA = "scarab-bench-view/1"
MIN_DELIVERED = 0.95
OVERRUN_ALLOWANCE = 0.001  # of the ticks, as the loop bench allows over the floor's missed deadlines


class AttachedView:
    """A `scarabd.view` process and a Foxglove client process subscribed to every per-tick
    channel (each its own process: neither shares the measured daemon's GIL, as a user's
    Foxglove would not), counting what reaches the client. A context manager around the
    measured window; `result()` afterwards."""

    def __init__(self, telemetry: str):
        self.telemetry = telemetry
        self.view: subprocess.Popen | None = None
        self.client: subprocess.Popen | None = None
        self._got: dict = {}
        self._summary = ""

    def __enter__(self) -> "AttachedView":
        from lab.bench.foxglove_client import serving_port
        from scarabd.foxglove_frames import CHANNELS

        self.view = subprocess.Popen([sys.executable, "-m", "scarabd.view", "--telemetry", self.telemetry,
                                      "--port", "0", "--wait", "30"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            port, _ = serving_port(self.view.stderr)
            self.client = subprocess.Popen([sys.executable, "-m", "lab.bench.foxglove_client",
                                            f"ws://127.0.0.1:{port}", *CHANNELS],
                                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            if self.client.stdout.readline().strip() != "subscribed":
                raise RuntimeError("the bench's Foxglove client did not subscribe")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None and self.client.poll() is None:
            try:
                out, _ = self.client.communicate(input="", timeout=60)  # stdin closed: it reports
                self._got = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
            except (subprocess.TimeoutExpired, ValueError):
                self.client.kill()
                self.client.communicate()
        if self.view is not None and self.view.poll() is None:
            self.view.send_signal(signal.SIGINT)
            try:
                _, err = self.view.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                self.view.kill()
                _, err = self.view.communicate()
            lines = [ln for ln in (err or "").splitlines() if ln.strip()]
            self._summary = lines[-1] if lines else ""

    def result(self) -> dict:
        """Ticks that reached the client (distinct tick numbers on /joints over their span), and
        the messages per channel."""
        ticks = set(self._got.get("ticks", ()))
        span = max(ticks) - min(ticks) + 1 if ticks else 0
        return {"ticks_delivered": len(ticks), "tick_span": span,
                "delivered_fraction": len(ticks) / span if span else None,
                "messages": self._got.get("messages", {}), "view_summary": self._summary}


def run_pairs(seconds: float, pairs: int, fifo: bool | None = None, progress=None) -> list[dict]:
    """`pairs` x (without, with) the view, the order turned each pair."""
    from lab.bench.loop import bench_loop

    runs = []
    for i in range(pairs):
        for attached in ((False, True) if i % 2 == 0 else (True, False)):
            if progress:
                progress(f"pair {i + 1}/{pairs}: view {'attached' if attached else 'not attached'}")
            run = bench_loop(seconds, fifo=fifo, attach=AttachedView if attached else None)
            run.update(pair=i + 1, view_attached=attached)
            runs.append(run)
    return runs


def _overrun_rates(runs: list[dict]) -> list[float]:
    return [(r.get("overruns") or 0) / r["ticks"] for r in runs if r.get("ticks")]


def _median(values: list[float]) -> float | None:
    values = sorted(values)
    n = len(values)
    return None if n == 0 else (values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2]))


def verdict(runs: list[dict]) -> dict:
    """Per-run overrun rates, compared by their medians: one slow spell of the host in one run
    moves a median of three no more than it moves the floor beside the loop bench's runs."""
    without = [r for r in runs if not r["view_attached"]]
    with_view = [r for r in runs if r["view_attached"]]
    delivered = [(r.get("view") or {}).get("delivered_fraction") for r in with_view]
    rate_without, rate_with = _median(_overrun_rates(without)), _median(_overrun_rates(with_view))
    delivered_ok = bool(delivered) and all(d is not None and d >= MIN_DELIVERED for d in delivered)
    overruns_ok = rate_without is not None and rate_with is not None and rate_with <= rate_without + OVERRUN_ALLOWANCE
    return {"delivered_fraction_min": min((d for d in delivered if d is not None), default=None),
            "overrun_rate_without": rate_without, "overrun_rate_with": rate_with,
            "overrun_rates_without": _overrun_rates(without), "overrun_rates_with": _overrun_rates(with_view),
            "delivered_ok": delivered_ok, "overruns_ok": overruns_ok, "ok": delivered_ok and overruns_ok}


def run(seconds: float = 20.0, pairs: int = 3, fifo: bool | None = None, progress=None) -> dict:
    from lab.bench.loop import machine_info

    load_before = os.getloadavg()
    runs = run_pairs(seconds, pairs, fifo, progress)
    return {"schema": SCHEMA, "machine": machine_info(), "seconds_per_run": seconds, "pairs": pairs,
            "load_before": load_before, "load_after": os.getloadavg(),
            "targets": {"delivered_fraction": MIN_DELIVERED, "overrun_allowance": OVERRUN_ALLOWANCE},
            "runs": runs, "verdict": verdict(runs)}


def format_row(r: dict) -> str:
    j = r.get("jitter_us", {})
    v = r.get("view") or {}
    got = (f"  delivered {v.get('ticks_delivered')}/{v.get('tick_span')} ticks "
           f"({100 * (v.get('delivered_fraction') or 0):.1f} %)") if r["view_attached"] else ""
    return (f"pair {r['pair']} view {'on ' if r['view_attached'] else 'off'}  jitter p99 {j.get('p99', 0):.0f} us  "
            f"overruns {r.get('overruns')} of {r.get('ticks')} ticks  fifo {'on' if r.get('fifo') else 'off'}{got}")
