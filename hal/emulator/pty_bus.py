"""Serve an emulated AX-12 chain on a pseudo-terminal, so the unmodified SDK can talk to it.

    with PtyBus(AX12Chain()) as bus:
        port = PortHandler(bus.path)   # any serial client works

The chain runs in one background thread with a select() loop (microsecond timeouts; epoll's
are milliseconds, too coarse for 200 µs replies). Hold `bus.lock` to touch the chain or its
backend from another thread. The loop also steps the backend's physics (`advance(dt)`) when it
has one. `python -m hal.emulator.pty_bus --ids 1-18 --faults drop=0.01` serves until Ctrl-C.
"""
from __future__ import annotations

import argparse
import errno
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from typing import Callable, Protocol

from hal.emulator.bus import AX12Chain, parse_ids
from hal.emulator.faults import FaultSpecError

_BAUDS = {getattr(termios, f"B{b}"): b for b in (
    9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000,
    1500000, 2000000, 2500000, 3000000, 3500000, 4000000) if hasattr(termios, f"B{b}")}


class WireChain(Protocol):
    """What PtyBus needs from the thing it serves (AX12Chain, or a test double)."""

    def feed(self, data: bytes, now: float | None = None, baud: float | None = None) -> bytes: ...

    def poll(self, now: float | None = None) -> bytes: ...

    def next_due(self) -> float | None: ...


class PtyBus:
    """A pty whose far end is `chain`. `path` is the slave device for the host to open."""

    def __init__(self, chain: WireChain, *, physics_period: float = 0.001,
                 step: Callable[[float], None] | None = None, check_baud: bool = True):
        self.chain = chain
        self.lock = threading.RLock()
        self.physics_period = physics_period
        backend_advance = getattr(getattr(chain, "backend", None), "advance", None)
        self._step = step if step is not None else backend_advance
        self.check_baud = check_baud
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # clean 8-bit pipe even before the host opens it
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.bytes_in = self.bytes_out = self.bytes_lost = 0
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Bus time: seconds since the server was created (fault `@time`s count from here)."""
        return time.monotonic() - self._t0

    def start(self) -> "PtyBus":
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name=f"pty-bus {self.path}", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the pty; raises if the loop had died of an exception."""
        if not self._stop.is_set():
            self._stop.set()
            os.write(self._wake_w, b"x")
            if self._thread is not None:
                self._thread.join(timeout=5)
            for fd in (self._master, self._slave, self._wake_r, self._wake_w):
                try:
                    os.close(fd)
                except OSError:
                    pass
        if self.error is not None:
            raise RuntimeError(f"pty bus loop died: {self.error!r}") from self.error

    def __enter__(self) -> "PtyBus":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- loop ------------------------------------------------------------------------------

    def _host_baud(self) -> int | None:
        if not self.check_baud:
            return None
        try:
            return _BAUDS.get(termios.tcgetattr(self._slave)[4])
        except termios.error:
            return None

    def _write(self, data: bytes) -> None:
        while data:
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                self.bytes_lost += len(data)  # host not reading: its UART buffer overflows
                return
            except OSError:
                self.bytes_lost += len(data)
                return
            self.bytes_out += n
            data = data[n:]

    def _loop(self) -> None:
        try:
            last_step = self.now()
            while not self._stop.is_set():
                now = self.now()
                with self.lock:
                    if self._step is not None and now - last_step >= self.physics_period:
                        self._step(now - last_step)
                        last_step = now
                    out = self.chain.poll(now)
                    due = self.chain.next_due()
                if out:
                    self._write(out)
                timeout = None
                if self._step is not None:
                    timeout = max(0.0, last_step + self.physics_period - now)
                if due is not None:
                    timeout = max(0.0, due - now) if timeout is None else min(timeout, max(0.0, due - now))
                ready, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
                if self._master in ready:
                    self._receive()
        except BaseException as exc:  # a bug, never bad input: keep it for stop() to raise
            self.error = exc

    def _receive(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open (cannot happen while we hold one)
                time.sleep(0.001)
                return
            raise
        if not data:
            return
        self.bytes_in += len(data)
        baud = self._host_baud()
        with self.lock:
            out = self.chain.feed(data, self.now(), baud)
        if out:
            self._write(out)


def serve(chain: AX12Chain, *, out=sys.stdout) -> None:
    """Serve `chain` until SIGINT/SIGTERM, printing the pty path first (`scarab emulate`)."""
    done = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with PtyBus(chain) as bus:
            print(bus.path, file=out, flush=True)
            while not done.wait(0.2):
                if bus.error is not None:
                    break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hal.emulator.pty_bus",
                                     description="Serve an emulated AX-12A chain on a pty.")
    parser.add_argument("--ids", default="1-18", help="servo IDs in chain order, e.g. 1-18 or 1,2,5-7")
    parser.add_argument("--faults", default="", help="fault spec, e.g. drop=0.01,missing=7,brownout@2.0")
    parser.add_argument("--factory", action="store_true", help="factory EEPROM (Return Delay 500 us)")
    parser.add_argument("--no-wire-timing", action="store_true", help="reply as fast as possible")
    args = parser.parse_args(argv)
    try:
        chain = AX12Chain(parse_ids(args.ids), faults=args.faults or None,
                          eeprom={} if args.factory else None, wire_timing=not args.no_wire_timing)
    except (ValueError, FaultSpecError) as exc:
        print(f"pty_bus: {exc}", file=sys.stderr)
        return 2
    serve(chain)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
