"""systemd's notify protocol without dependencies: READY, STATUS, WATCHDOG, STOPPING.

A notification is one datagram of `KEY=value` lines on the AF_UNIX socket named by
$NOTIFY_SOCKET (a leading '@' names an abstract-namespace socket); outside systemd the variable
is unset and every call is a no-op. The watchdog interval comes from $WATCHDOG_USEC, and only
applies to us if $WATCHDOG_PID is unset or our pid (sd_watchdog_enabled(3)). Reference:
realtime-daemon.md section 2.2. The datagram is tiny and never blocks for long, so it is sent
straight from the asyncio thread.
"""
from __future__ import annotations

import os
import socket
from typing import Mapping

STATUS_MAX = 200  # systemctl status shows one line; keep STATUS= short


def notify_address(env: Mapping[str, str] | None = None) -> str | None:
    """The socket address to send to (abstract names start with NUL), or None."""
    addr = (os.environ if env is None else env).get("NOTIFY_SOCKET")
    if not addr:
        return None
    return "\0" + addr[1:] if addr[0] == "@" else addr


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """WatchdogSec= as systemd passed it, or None when no watchdog applies to this process.
    A malformed value counts as no watchdog rather than a crash at start-up."""
    env = os.environ if env is None else env
    usec, wpid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
    try:
        usec_value = int(usec) if usec else 0
        if wpid and int(wpid) != (os.getpid() if pid is None else pid):
            return None
    except ValueError:
        return None
    return usec_value / 1e6 if usec_value > 0 else None


def message(**fields) -> str:
    """KEY=value lines; values lose their newlines so a field can never inject another one."""
    return "\n".join(f"{k}={str(v).replace(chr(10), ' ')}" for k, v in fields.items())


class Notifier:
    """Sends notifications to the address found at construction; counts what failed."""

    def __init__(self, env: Mapping[str, str] | None = None):
        self.address = notify_address(env)
        self.failures = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields) -> bool:
        """True if the datagram went out; False outside systemd or if the socket is gone."""
        return bool(fields) and self.send_raw(message(**fields))

    def send_raw(self, state: str) -> bool:
        if self.address is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(self.address)
                s.sendall(state.encode())
            return True
        except OSError:  # systemd went away or never listened: never fatal for the robot
            self.failures += 1
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.send(READY=1, **({"STATUS": status[:STATUS_MAX]} if status else {}))

    def status(self, text: str) -> bool:
        return self.send(STATUS=text[:STATUS_MAX])

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        return self.send(STOPPING=1, **({"STATUS": status[:STATUS_MAX]} if status else {}))


def sd_notify(state: str) -> bool:
    """One raw notification ("READY=1\\nSTATUS=..."), for callers that build the text."""
    return Notifier().send_raw(state)
