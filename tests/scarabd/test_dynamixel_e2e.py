"""scarabd --hal dynamixel walks the robot served by `scarab emulate`, byte for byte through the
unmodified dynamixel-sdk on two pseudo-terminals, and says in telemetry which samples were
stale or lost."""
import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zmq

BIN = os.path.dirname(sys.executable)


def _start(args, tmp_path, name):
    log = open(tmp_path / f"{name}.log", "w+")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, text=True), log


def _ports(log, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        log.seek(0)
        ports = dict(line.split()[:2] for line in log if line.startswith(("left ", "right ")))
        if {"left", "right"} <= set(ports):
            return ports
        time.sleep(0.1)
    raise AssertionError("scarab emulate printed no pty paths")


def _ctl(ep, *args):
    return subprocess.run([f"{BIN}/scarabctl", "-c", ep["cmd"], "-t", ep["tel"], "--timeout", "2", *args],
                          capture_output=True, text=True, timeout=60)


def _wait_standing(ep, timeout=60.0):
    """Stand-up takes 2-3 s of ticks; a slow host skips deadlines, so wait for the state."""
    deadline = time.monotonic() + timeout
    status = None
    while time.monotonic() < deadline:
        r = _ctl(ep, "status", "--json")
        if r.returncode == 0:
            status = json.loads(r.stdout)
            if status["robot"]["state"] == "standing":
                return
        time.sleep(0.2)
    raise AssertionError(f"not standing after {timeout} s; last status: {status}")


def _wait_answering(ep, log_path, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _ctl(ep, "status").returncode == 0:
            return
        time.sleep(0.2)
    raise AssertionError(log_path.read_text())


class Telemetry:
    def __init__(self, endpoint):
        self.ctx = zmq.Context.instance()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(endpoint)

    def messages(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if self.sub.poll(200):
                topic, body = self.sub.recv_multipart()
                yield topic.decode(), msgpack.unpackb(body)

    def close(self):
        self.sub.close(0)


@pytest.fixture
def robot_on_the_bus(tmp_path, request):
    faults = request.param
    emu_args = [f"{BIN}/scarab", "emulate", "--world", "flat"] + (["--faults", faults] if faults else [])
    emu, emu_log = _start(emu_args, tmp_path, "emulate")
    daemon = None
    try:
        ports = _ports(emu_log)
        ep = {"cmd": f"ipc://{tmp_path}/c.ipc", "tel": f"ipc://{tmp_path}/t.ipc"}
        # The pty emulator is a Python process beside the daemon on the same cores: on a slow
        # host a bus cycle takes longer than the 10 ms tick (10-17 ms measured in one CI run,
        # wire model 3.9 ms), and a reply can come later than the 3 ms packet timeout (one CI
        # run: five in a row from one servo, a false servo-lost stop before the stand ended).
        # So these tests wait 20 ms for a reply and let ticks overrun: the overrun-storm stop,
        # right on a robot, would end the walk they are about. It is tested on its own
        # (test_daemon, test_systemd), and the default timeout by the HAL's own tests.
        config = tmp_path / "scarabd.toml"
        config.write_text("[hal]\npacket_timeout_ms = 20\n[safety]\nmax_consecutive_overruns = 10000\n")
        args = [f"{BIN}/scarabd", "--config", str(config), "--hal", "dynamixel", "--port", f"left={ports['left']}",
                "--port", f"right={ports['right']}", "--command-endpoint", ep["cmd"],
                "--telemetry-endpoint", ep["tel"], "--log-format", "json"]
        daemon, _ = _start(args, tmp_path, "daemon")
        _wait_answering(ep, tmp_path / "daemon.log")
        ep["restart"] = lambda: _start(args, tmp_path, "daemon2")[0]  # a second daemon, same robot
        yield ep, daemon
    finally:
        for p in (daemon, emu):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()


@pytest.mark.slow
@pytest.mark.parametrize("robot_on_the_bus", ["drop=0.01,corrupt=0.01,seed=3"], indirect=True)
def test_walks_through_the_real_driver_and_reports_stale_samples(robot_on_the_bus):
    ep, daemon = robot_on_the_bus
    tel = Telemetry(ep["tel"])
    try:
        assert _ctl(ep, "stand").returncode == 0
        _wait_standing(ep)
        walk = subprocess.Popen([f"{BIN}/scarabctl", "-c", ep["cmd"], "-t", ep["tel"], "walk",
                                 "--vx", "0.02", "--duration", "6"], stdout=subprocess.DEVNULL)
        ticks = [m for topic, m in tel.messages(6) if topic == "tick"]
        walk.wait(30)
    finally:
        tel.close()
    assert ticks, "no telemetry"
    states = [m["robot"]["state"] for m in ticks]
    assert "walking" in states
    ticks = ticks[states.index("walking"):]  # (the socket also queued ticks from before the stand)
    assert max(m["robot"]["swings"] for m in ticks) > min(m["robot"]["swings"] for m in ticks)
    assert all(m["lifecycle"] == "active" for m in ticks)  # no safety stop for a few bad replies
    # 1 % of replies dropped or corrupted: some samples are stale, and telemetry says which
    assert any(m["stale"] for m in ticks)
    stale = next(m for m in ticks if m["stale"])
    assert any(a > 0 for leg in stale["legs"].values() for a in leg["age"])
    assert daemon.poll() is None


@pytest.mark.slow
# 20 s of bus time: after the daemon is up and subscribed even on a slow host (startup can take 10 s)
@pytest.mark.parametrize("robot_on_the_bus", ["missing=7@20"], indirect=True)
def test_a_servo_lost_mid_walk_is_reported_and_the_robot_stops_safely(robot_on_the_bus):
    ep, daemon = robot_on_the_bus
    tel = Telemetry(ep["tel"])
    events, ticks = [], []
    walk = None
    try:
        assert _ctl(ep, "stand").returncode == 0
        for topic, m in tel.messages(60):
            (events if topic == "event" else ticks).append(m) if topic in ("event", "tick") else None
            # walk once standing (a slow host may still be standing up when the servo goes)
            if walk is None and topic == "tick" and m["robot"]["state"] == "standing":
                walk = subprocess.Popen([f"{BIN}/scarabctl", "-c", ep["cmd"], "-t", ep["tel"], "walk",
                                         "--vx", "0.02", "--duration", "40"], stdout=subprocess.DEVNULL)
            if topic == "tick" and m["lifecycle"] == "inactive" and any(e["event"] == "servo_lost" for e in events):
                break
    finally:
        if walk is not None:
            walk.kill()
        tel.close()
    lost = [e for e in events if e["event"] == "servo_lost"]
    assert lost and lost[0]["joints"] == [15]  # servo 7 = RR coxa, joint index 5 * 3
    first = next(i for i, m in enumerate(ticks) if m["lost"])
    assert first > 0 and not ticks[first - 1]["lost"], [(m["tick"], m["lifecycle"], m["lost"]) for m in ticks[:5]]
    assert ticks[-1]["lifecycle"] == "inactive" and ticks[-1]["torque"] is False
    assert daemon.poll() is None


@pytest.mark.slow
@pytest.mark.parametrize("robot_on_the_bus", [""], indirect=True)
def test_a_daemon_killed_with_the_robot_up_is_replaced_without_dropping_it(robot_on_the_bus, tmp_path):
    """A watchdog kill (SIGABRT) or a crash leaves the servos holding the robot up; systemd
    restarts scarabd, which must adopt the standing robot and sit it down, not go limp under it."""
    ep, daemon = robot_on_the_bus
    assert _ctl(ep, "stand").returncode == 0
    _wait_standing(ep)
    daemon.kill()
    daemon.wait(10)
    second = ep["restart"]()
    try:
        _wait_answering(ep, tmp_path / "daemon2.log")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            r = _ctl(ep, "status", "--json")
            if r.returncode == 0 and json.loads(r.stdout)["lifecycle"] == "inactive":
                break
            time.sleep(0.2)
        events = [json.loads(line) for line in (tmp_path / "daemon2.log").read_text().splitlines()
                  if line.startswith("{")]
        names = [(e["event"], e.get("new", e.get("enabled"))) for e in events]
        assert ("adopted", None) in names, names
        # torque goes off once, at the end of the sit, never at start: the robot was not dropped
        assert names.count(("torque", False)) == 1
        assert names.index(("adopted", None)) < names.index(("lifecycle", "stopping")) < names.index(("torque", False))
        status = json.loads(_ctl(ep, "status", "--json").stdout)
        assert status["robot"]["state"] == "sitting"
    finally:
        second.send_signal(signal.SIGTERM)
        try:
            second.wait(15)
        except subprocess.TimeoutExpired:
            second.kill()
