"""systemd integration: the notify protocol, the watchdog health rule, the unit and udev files,
and the daemon under a fake notify socket (READY, STATUS, periodic WATCHDOG that stops while
the control loop is stalled)."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from scarabd.sdnotify import Notifier, message, notify_address, watchdog_interval_s
from scarabd.watchdog import LoopSample, WatchdogPolicy, WatchdogState, assess, ping_period_s

SYSTEMD_DIR = Path(__file__).resolve().parents[2] / "systemd"
MS = 1_000_000


class NotifyReceiver:
    """A fake systemd: a datagram socket collecting (monotonic time, text) of every message."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, field: str) -> list[float]:
        return [t for t, m in list(self.messages) if field in m.split("\n")]

    def wait_for(self, predicate, timeout: float, what: str) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, m in list(self.messages):
                if predicate(t, m):
                    return t
            time.sleep(0.02)
        raise AssertionError(f"no {what} within {timeout} s; got {[m for _, m in self.messages]}")

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


# --- the notify protocol ------------------------------------------------------------------------


def test_notifier_sends_one_datagram_to_a_path_and_to_an_abstract_socket(tmp_path):
    for address in (str(tmp_path / "n.sock"), f"@scarabd-test-{os.getpid()}"):
        rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        rx.bind(notify_address({"NOTIFY_SOCKET": address}))
        rx.settimeout(5)
        try:
            n = Notifier({"NOTIFY_SOCKET": address})
            assert n.ready("inactive; hal mock") and n.watchdog() and n.status("x\nWATCHDOG=1")
            assert rx.recv(4096) == b"READY=1\nSTATUS=inactive; hal mock"
            assert rx.recv(4096) == b"WATCHDOG=1"
            # A status text cannot smuggle in a second field (a fake watchdog ping).
            assert rx.recv(4096) == b"STATUS=x WATCHDOG=1"
        finally:
            rx.close()


def test_notifier_is_a_no_op_outside_systemd_and_survives_a_vanished_socket(tmp_path):
    assert not Notifier({}).enabled and Notifier({}).ready() is False
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert gone.watchdog() is False and gone.failures == 1
    assert message(READY=1, STATUS="a") == "READY=1\nSTATUS=a"


@pytest.mark.parametrize("env, expected", [
    ({"WATCHDOG_USEC": "2000000"}, 2.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4242"}, 2.0),   # our pid below
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),     # meant for another process
    ({}, None),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "two seconds"}, None),
])
def test_watchdog_interval_follows_sd_watchdog_enabled(env, expected):
    assert watchdog_interval_s(env, pid=4242) == expected


# --- the health rule (pure) ---------------------------------------------------------------------


def sample(now_ms, beat_ms, ticks=0, skipped=0, age=0):
    return LoopSample(now_ms * MS, beat_ms * MS, ticks, skipped, age)


def test_health_rule_fresh_heartbeat_is_healthy_and_a_silent_loop_is_not():
    assert assess(None, sample(1000, 995)) is None
    assert "silent" in assess(None, sample(1000, 600))
    assert "not ticked" in assess(None, sample(1000, 0))


def test_health_rule_overrun_storm_and_stale_bus():
    prev = sample(0, 0 + 1, ticks=100, skipped=0)
    assert assess(prev, sample(500, 495, ticks=150, skipped=0)) is None
    assert assess(prev, sample(500, 495, ticks=140, skipped=10)) is None  # a few overruns: fine
    assert "overrun storm" in assess(prev, sample(500, 495, ticks=115, skipped=35))
    assert assess(None, sample(500, 495, age=50)) is None  # half a second without a good read
    assert "stale" in assess(None, sample(500, 495, age=150))
    assert assess(None, sample(500, 495, age=None)) is None  # no read (ERROR state): not a hang
    strict = WatchdogPolicy(heartbeat_timeout_s=0.001)
    assert "silent" in assess(None, sample(1000, 995), strict)


def test_watchdog_state_reports_only_the_flips():
    st = WatchdogState()
    assert st.check(sample(0, 0 + 1)) == (True, False)
    assert st.check(sample(500, 100)) == (False, True)   # stalled: withheld, reported once
    assert st.check(sample(1000, 100)) == (False, False)
    assert st.check(sample(1500, 1495)) == (True, True)  # recovered
    assert st.pings_withheld == 2 and st.reason is None
    assert ping_period_s(2.0) == 1.0


# --- the unit file and the udev rule ------------------------------------------------------------


def unit_settings(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_unit_keeps_serial_and_sched_fifo_working():
    s = unit_settings(SYSTEMD_DIR / "scarabd.service")
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"] and s["Restart"] == ["on-failure"]
    assert s["WatchdogSec"] == ["2s"] and s["User"] == ["scarab"] and s["SupplementaryGroups"] == ["dialout"]
    assert int(s["LimitRTPRIO"][0]) >= 45  # the control thread's default priority
    assert "char-ttyUSB rw" in s["DeviceAllow"] and s["DevicePolicy"] == ["closed"]
    assert "RuntimeDirectory" in s and s["ProtectSystem"] == ["strict"]
    for forbidden in ("RestrictRealtime", "PrivateDevices", "DynamicUser", "MemoryDenyWriteExecute"):
        assert forbidden not in s, f"{forbidden}= breaks SCHED_FIFO, the serial ports or the ipc group"


def test_udev_rule_sets_the_latency_timer_and_the_links_the_robot_names():
    from gait.robot import load_robot

    rules = (SYSTEMD_DIR / "99-scarab-usb2ax.rules").read_text()
    assert 'ATTR{latency_timer}="1"' in rules
    for bus in load_robot().buses:
        link = bus.port.removeprefix("/dev/")
        assert f'SYMLINK+="{link}"' in rules, f"no udev link for bus {bus.name} ({bus.port})"
    sysusers = (SYSTEMD_DIR / "scarabd.sysusers.conf").read_text()
    assert "m scarab dialout" in sysusers


def test_example_config_is_valid():
    from scarabd.config import load_config

    cfg = load_config(SYSTEMD_DIR / "config.toml")
    assert cfg.hal == "dynamixel" and cfg.fifo is None


def test_check_config_validates_without_opening_anything(tmp_path, capsys):
    from scarabd.daemon_main import main

    example = str(SYSTEMD_DIR / "config.toml")
    endpoints = ["--command-endpoint", f"ipc://{tmp_path}/c.ipc", "--telemetry-endpoint", f"ipc://{tmp_path}/t.ipc"]
    # The robot's adapters are not here: one line naming the missing port, exit 2.
    assert main(["--check-config", "--config", example, *endpoints]) == 2
    err = capsys.readouterr().err
    assert "/dev/scarab-" in err and err.count("\n") == 1
    # Any character device we may open stands in for them (only existence and access are checked).
    assert main(["--check-config", "--config", example, *endpoints,
                 "--port", "left=/dev/null", "--port", "right=/dev/null"]) == 0
    assert "configuration OK" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('[estimator]\nname = "oe:/nonexistent.model"\n')
    assert main(["--check-config", "--config", str(bad), "--hal", "mock", *endpoints]) == 2
    assert "nonexistent.model" in capsys.readouterr().err
    assert list(tmp_path.glob("*.ipc")) == []  # nothing was bound


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (apt-get install systemd)")
def test_unit_passes_systemd_analyze_verify(tmp_path):
    # verify checks that ExecStart= exists: point it at this checkout's venv instead of /opt.
    scarabd = str(Path(sys.executable).parent / "scarabd")
    unit = tmp_path / "scarabd.service"
    unit.write_text((SYSTEMD_DIR / "scarabd.service").read_text().replace("/opt/scarabd/venv/bin/scarabd", scarabd))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on unknown keys or bad values but warns: any line about our unit fails.
    ours = [line for line in (r.stdout + r.stderr).splitlines() if "scarabd.service" in line]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr


# --- the daemon under a notify socket ---------------------------------------------------------


def test_daemon_notifies_ready_status_watchdog_and_withholds_the_watchdog_while_stalled(
        start_daemon, tmp_path, monkeypatch):
    from scarabd.ctl import CommandFailed

    rx = NotifyReceiver(str(tmp_path / "notify.sock"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")  # pings every 0.5 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    try:
        d = start_daemon("--fault-injection", hal="mock")
        ready = rx.wait_for(lambda t, m: "READY=1" in m.split("\n"), 30, "READY=1")
        assert any("STATUS=inactive" in m for _, m in rx.messages)
        rx.wait_for(lambda t, m: len([x for x in rx.times("WATCHDOG=1") if x > ready]) >= 3, 15,
                    "3 watchdog pings while healthy")

        wd_status = d.status()["watchdog"]
        assert wd_status["interval_s"] == 1.0 and wd_status["healthy"] and d.status()["curve"] is False
        d.stand()  # a lifecycle change shows in `systemctl status`
        rx.wait_for(lambda t, m: m.startswith("STATUS=active"), 10, "STATUS=active")

        stall_s = 3.5
        stall_start = time.monotonic()
        with pytest.raises(CommandFailed):  # the reply times out while the loop is blocked
            d.call("inject", fault="stall_loop", target="all", value=stall_s)
        rx.wait_for(lambda t, m: "UNHEALTHY" in m and t > stall_start, 10, "STATUS=UNHEALTHY")
        stall_end = stall_start + stall_s
        rx.wait_for(lambda t, m: m == "WATCHDOG=1" and t > stall_end, 15, "a ping after the stall")
        # Without the rule a ping would come every 0.5 s through the stall. The window leaves
        # 1 s for the command to reach the loop (the stall starts then) and the heartbeat to age.
        during = [round(t - stall_start, 2) for t in rx.times("WATCHDOG=1") if stall_start + 1.0 < t < stall_end - 0.2]
        assert not during, f"watchdog pings {during} s into a {stall_s} s stall of the control loop"
        assert '"watchdog_withheld"' in d.log() and d.status()["watchdog"]["pings_withheld"] >= 2

        d.call("shutdown")
        rx.wait_for(lambda t, m: "STOPPING=1" in m.split("\n"), 20, "STOPPING=1")
        assert d.proc.wait(30) == 0
    finally:
        rx.close()
