"""scarabctl: the pure teleop and formatting parts, then the executable against a daemon."""
from __future__ import annotations

import json
import os
import pty
import select
import socket
import subprocess
import termios
import time

import pytest

from scarabd.ctl_format import format_message, format_status
from scarabd.teleop import decode_keys, teleop_key

from conftest import VENV_BIN

LIMITS = {"vx": 0.02, "vy": 0.02, "yaw_rate": 0.1}
ZERO = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}


def test_keys_and_arrow_sequences_decode():
    assert decode_keys(b"wA\x1b[A\x1b[B\x1bOC\x1b[D \x03\x1b") == [
        "w", "a", "up", "down", "right", "left", "space", "ctrl-c", "esc"]


def test_teleop_keys_step_clamp_and_stop():
    v, action = teleop_key("w", ZERO, LIMITS)
    assert action is None and v["vx"] == pytest.approx(0.004)
    for _ in range(10):
        v, _ = teleop_key("up", v, LIMITS)
    assert v["vx"] == pytest.approx(0.02)  # clamped at the limit
    v, _ = teleop_key("q", v, LIMITS)
    v, _ = teleop_key("d", v, LIMITS)
    assert v["yaw_rate"] == pytest.approx(0.02) and v["vy"] == pytest.approx(-0.004)
    v, action = teleop_key("space", v, LIMITS)
    assert action == "stop" and v == ZERO
    assert teleop_key("x", v, LIMITS)[1] == "quit" and teleop_key("r", v, LIMITS)[1] == "stand"
    assert teleop_key("?", v, LIMITS) == (v, None)


def test_formatting_survives_partial_messages():
    assert "lifecycle None" in format_status({})
    status = {"version": "0.1.0", "pid": 1, "hal": "mock", "lifecycle": "active",
              "robot": {"state": "walking"}, "command": {"velocity": [0.01, 0, 0], "deadman_s": 0.3},
              "pose": {"position": [0.1, 0.0, None], "yaw": 0.2, "source": "commanded_odometry"},
              "loop": {"ticks": 5, "overruns": 0, "last_second": {"jitter_us": {"p99": 12.0}}},
              "realtime": {"fifo": True}}
    text = format_status(status)
    assert "walking" in text and "commanded_odometry" in text and "fifo yes" in text
    assert "[event]" in format_message("event", {"type": "event", "t": 1.0, "event": "deadman_stop"})


def _scarabctl(*args, timeout=30):
    return subprocess.run([str(VENV_BIN / "scarabctl"), *args], capture_output=True, text=True, timeout=timeout)


def test_no_daemon_on_ipc_is_one_line_and_exit_1(tmp_path):
    r = _scarabctl("--command-endpoint", f"ipc://{tmp_path}/none.ipc", "status")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "not running" in r.stderr
    r = _scarabctl("--telemetry-endpoint", f"ipc://{tmp_path}/none.ipc", "telemetry")
    assert r.returncode == 1 and r.stderr.count("\n") == 1


def test_no_daemon_on_tcp_gives_up_after_the_retries():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _scarabctl("--command-endpoint", f"tcp://127.0.0.1:{port}", "--timeout", "0.2", "--retries", "2", "stand")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "no reply" in r.stderr and "2 tries" in r.stderr


def test_scarabctl_drives_the_daemon(daemon):
    r = daemon.ctl("status")
    assert r.returncode == 0 and "lifecycle inactive" in r.stdout, r.stderr
    assert "\ncalibrate idle\n" in r.stdout  # no calibration since it started
    # the default model's levels were simulated in our world (its file says so): status names it
    assert "estimator levels of every leg simulated in our world" in r.stdout
    assert json.loads(daemon.ctl("status", "--json").stdout)["schema"] == "scarab-telemetry/1"
    r = daemon.ctl("walk", "--vx", "0.01", "--duration", "1")
    assert r.returncode == 1 and "refused (rejected)" in r.stderr and "stand up first" in r.stderr
    assert daemon.ctl("stand").returncode == 0
    daemon.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing")

    walk = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--command-endpoint", daemon.command, "walk",
                             "--vx", "0.01", "--yaw", "0.02", "--duration", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tel = daemon.ctl("telemetry", "--topic", "state", "--count", "5", "--json")
    out, err = walk.communicate(timeout=30)
    # (a refusal here has been a safety stop of a starved host: the daemon's log says which)
    assert walk.returncode == 0 and "walking: vx +0.0" in out and "stopped" in out, \
        err + "\n" + "\n".join(line for line in daemon.log().splitlines() if '"safety"' in line or "stop" in line)[-3000:]
    lines = [json.loads(line) for line in tel.stdout.splitlines()]
    assert tel.returncode == 0 and len(lines) == 5
    assert all(m["topic"] == "state" and m["schema"] == "scarab-telemetry/1" for m in lines)
    assert "walking" in {m["robot"]["state"] for m in lines}
    s = daemon.wait_for(lambda s: s["robot"]["state"] == "standing", what="stop after walk --duration")
    assert s["counters"]["deadman_stops"] == 0  # stopped by scarabctl's stop, not the deadman

    assert daemon.ctl("gait", "wave").returncode == 0
    assert daemon.ctl("mode", "regular").returncode == 0
    r = daemon.ctl("estimator", "oe", "--leg", "LF")
    assert r.returncode == 0 and "note: its decision levels on LF were simulated in our world" in r.stderr, r.stderr
    r = daemon.ctl("estimator", "threshold")
    assert r.returncode == 0 and r.stderr == ""
    assert "simulated in our world" not in daemon.ctl("status").stdout
    s = daemon.status()["robot"]
    assert (s["gait"], s["mode"]) == ("wave", "regular")
    r = daemon.ctl("estimator", "crystal-ball")
    assert r.returncode == 1 and "bad_args" in r.stderr
    r = daemon.ctl("walk", "--vx", "5")
    assert r.returncode == 1 and "out_of_range" in r.stderr and r.stderr.count("\n") == 1

    r = daemon.ctl("shutdown")
    assert r.returncode == 0
    assert daemon.proc.wait(30) == 0


def _read_until(fd, needle: bytes, timeout: float) -> bytes:
    buf = b""
    deadline = time.monotonic() + timeout
    while needle not in buf and time.monotonic() < deadline:
        if select.select([fd], [], [], 0.1)[0]:
            try:
                buf += os.read(fd, 4096)
            except OSError:
                break
    return buf


def test_teleop_in_a_terminal_walks_stops_and_restores_the_terminal(daemon):
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    proc = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--command-endpoint", daemon.command, "teleop"],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    try:
        assert b"space: stop" in _read_until(master, b"space: stop", 10)
        os.write(master, b"r")  # stand up
        daemon.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing")
        os.write(master, b"w\x1b[A")  # faster twice: w and the up arrow
        out = _read_until(master, b"walking", 5)
        assert b"vx +0.0" in out and b"walking" in out
        s = daemon.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        assert s["command"]["velocity"][0] > 0
        time.sleep(1.0)  # teleop keeps the deadman fed
        assert daemon.status()["counters"]["deadman_stops"] == 0
        os.write(master, b" ")
        daemon.wait_for(lambda s: s["robot"]["state"] == "standing", what="stopped")
        os.write(master, b"x")
        assert proc.wait(10) == 0
        assert termios.tcgetattr(slave) == before  # the terminal is restored
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        os.close(slave)


def test_teleop_without_a_terminal_is_a_usage_error(tmp_path):
    r = subprocess.run([str(VENV_BIN / "scarabctl"), "--command-endpoint", f"ipc://{tmp_path}/c.ipc", "teleop"],
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "terminal" in r.stderr


def test_status_into_a_pipe_whose_reader_left_is_no_traceback(daemon):
    """`scarabctl status | head`: head may be gone before scarabctl writes."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        r = subprocess.run([str(VENV_BIN / "scarabctl"), "--command-endpoint", daemon.command, "status"],
                           stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=30)
    finally:
        os.close(write_end)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr
