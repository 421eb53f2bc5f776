"""scarabd: the lifecycle and the control loop in-process, then the daemon as a subprocess
driven only through ZeroMQ (stand, walk, turn, stop, sit; deadman; garbage; SIGTERM)."""
from __future__ import annotations

import gc
import math
import signal
import subprocess
import time

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator.threshold import ThresholdEstimator
from gait.controller import CommandRejected, Controller, RobotState
from gait.robot import load_robot
from scarabd import commands as proto
from scarabd.lifecycle import Lifecycle, Supervisor
from scarabd.loop import ControlLoop
from hal.mirror import MirrorHAL
from scarabd.telemetry import POSE_GROUND_TRUTH, POSE_ODOMETRY, EventQueue, tick_message

from conftest import DAEMON_HAL, VENV_BIN

ROBOT = load_robot()
MS = 1_000_000


def make_controller():
    return Controller(ROBOT, ThresholdEstimator())


class Torque:
    def __init__(self):
        self.calls = []

    def __call__(self, enabled):
        self.calls.append(enabled)


def supervisor(deadman_s=0.5):
    torque, events = Torque(), EventQueue()
    sup = Supervisor(make_controller, torque, events.post, int(deadman_s * 1e9))
    sup.configure()
    return sup, torque, events


def run_ticks(sup, q, n, now, until=None):
    """Step the supervisor like the loop does with ideal servos (measured = last goals)."""
    for _ in range(n):
        now += 10 * MS
        goals = sup.step(now, q)
        if goals is not None:
            q = goals.copy()
        if until is not None and until():
            break
    return q, now


# --- the lifecycle, in-process -------------------------------------------------------------------


def test_lifecycle_stand_walk_sit_and_torque_only_off_when_seated():
    sup, torque, events = supervisor()
    assert sup.state is Lifecycle.INACTIVE and torque.calls == [False]
    q, now = sup.ctl.sit_joints(), 0
    assert sup.step(now, q) is None  # inactive: nothing is written
    with pytest.raises(CommandRejected):
        sup.apply("walk", {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.0}, now)
    sup.apply("stand", {}, now)
    assert sup.state is Lifecycle.ACTIVE and torque.calls == [False, True]
    q, now = run_ticks(sup, q, 1000, now, until=lambda: sup.ctl.state is RobotState.STANDING)
    result = sup.apply("walk", {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.0}, now)
    assert result["velocity"][0] == pytest.approx(0.01)
    q, now = run_ticks(sup, q, 20, now)
    sup.apply("sit", {}, now)  # while walking: finish the frame, stand, sit, torque off
    assert sup.state is Lifecycle.STOPPING
    q, now = run_ticks(sup, q, 2000, now, until=lambda: sup.state is Lifecycle.INACTIVE)
    assert sup.state is Lifecycle.INACTIVE and sup.ctl.state is RobotState.SITTING
    assert torque.calls == [False, True, False]
    names = [(n, f.get("new")) for _, n, f in events.drain()]
    assert ("lifecycle", "stopping") in names and ("lifecycle", "inactive") in names


def test_a_robot_found_holding_torque_is_adopted_where_it_is_and_sat_down_gently():
    """After a crash or a watchdog kill the servos still hold the robot up: the new daemon
    starts from the measured pose (no jump, no torque off under it), sits, then goes limp."""
    torque, events = Torque(), EventQueue()
    sup = Supervisor(make_controller, torque, events.post, int(0.5e9))
    sup.configure(held=True)
    assert torque.calls == [] and sup.torque_on and sup.state is Lifecycle.STOPPING
    standing = make_controller()._ik_all(make_controller().stand_feet())
    q = standing + 0.02 * np.sin(np.arange(18))  # wherever the last run left it
    goals = sup.step(0, q)
    assert np.abs(goals - q).max() < 0.01  # the first goals hold the measured pose
    steps, now = [], 0
    while sup.state is not Lifecycle.INACTIVE and now < 30_000 * MS:
        now += 10 * MS
        g = sup.step(now, q)
        if g is not None:
            steps.append(np.abs(g - q).max())
            q = g.copy()
    assert sup.state is Lifecycle.INACTIVE and sup.ctl.state is RobotState.SITTING
    assert torque.calls == [False]  # torque off once, when seated
    assert max(steps) < 0.05  # a smooth sit, no jump (rad per tick)
    names = [n for _, n, _ in events.drain()]
    assert names.index("adopted") < names.index("torque")


def test_deadman_stops_walking_and_a_refresh_keeps_it_going():
    sup, torque, events = supervisor(deadman_s=0.5)
    q, now = sup.ctl.sit_joints(), 0
    sup.apply("stand", {}, now)
    q, now = run_ticks(sup, q, 1000, now, until=lambda: sup.ctl.state is RobotState.STANDING)
    walk = {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.0}
    sup.apply("walk", walk, now)
    for _ in range(10):  # refreshed every 0.3 s for 3 s: no stop
        q, now = run_ticks(sup, q, 30, now)
        sup.apply("walk", walk, now)
    assert sup.ctl.state is RobotState.WALKING and sup.deadman_stops == 0
    q, now = run_ticks(sup, q, 2000, now, until=lambda: sup.ctl.state is RobotState.STANDING)
    assert sup.ctl.state is RobotState.STANDING and sup.deadman_stops == 1
    assert sup.state is Lifecycle.ACTIVE and torque.calls[-1] is True  # standing, not dropped
    assert any(n == "deadman_stop" for _, n, _ in events.drain())


def test_error_state_rejects_motion_and_reset_returns_to_inactive():
    sup, torque, _ = supervisor()
    sup.apply("stand", {}, 0)
    sup.fail("hal read: bus gone")
    assert sup.state is Lifecycle.ERROR and sup.step(0, sup.ctl.sit_joints()) is None
    with pytest.raises(CommandRejected, match="send reset"):
        sup.apply("stand", {}, 0)
    sup.apply("reset", {}, 0)
    assert sup.state is Lifecycle.INACTIVE and torque.calls[-1] is False
    assert sup.ctl.state is RobotState.SITTING
    with pytest.raises(CommandRejected):
        sup.apply("reset", {}, 0)


def test_shutdown_from_inactive_finishes_at_once():
    sup, _, _ = supervisor()
    sup.apply("shutdown", {}, 0)
    assert sup.finished
    with pytest.raises(CommandRejected, match="shutting down"):
        sup.apply("stand", {}, 0)


# --- the control loop, in-process with ideal servos ---------------------------------------------------


class FailingHAL(MirrorHAL):
    def __init__(self, initial, fail_after):
        super().__init__(initial)
        self.reads, self.fail_after = 0, fail_after

    def read(self):
        self.reads += 1
        if self.reads > self.fail_after:
            raise OSError("servo 7 not answering")
        return super().read()


def _loop(hal, **kw):
    events = EventQueue()
    sup = Supervisor(make_controller, hal.torque, events.post, int(0.5e9))
    sup.configure()
    return ControlLoop(hal, sup, events, fifo=False, **kw), sup


def test_loop_thread_answers_commands_and_publishes_frames():
    ctl = make_controller()
    hal = MirrorHAL(ctl.sit_joints())
    loop, sup = _loop(hal)
    loop.start()
    try:
        assert loop.started.wait(5)
        fut = loop.submit("stand", {}, time.monotonic_ns())
        assert fut.result(5)[0] == "ok"
        deadline = time.monotonic() + 10
        while sup.ctl.state is not RobotState.STANDING and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sup.ctl.state is RobotState.STANDING
        outcome, message = loop.submit("sit", {}, time.monotonic_ns()).result(5)
        assert outcome == "ok"
        outcome, message = loop.submit("walk", {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.0}, 0).result(5)
        assert outcome == "rejected" and "stopping" in message
        frame = loop.mailbox.take()
        msg = tick_message(frame, 0)
        assert msg["schema"] == "scarab-telemetry/1" and msg["tick"] > 100
        assert set(msg["legs"]) == {"LF", "LM", "LR", "RF", "RM", "RR"}
        assert len(msg["legs"]["LF"]["measured"]) == 3 and msg["pose"]["source"] == POSE_ODOMETRY
        assert set(msg["loop"]["phase_us"]) == {"read", "control", "write", "world"}
        assert loop.stats.count > 100
    finally:
        loop.stop()
    assert not loop.alive


def test_loop_turns_a_hal_fault_into_the_error_state_and_keeps_running():
    ctl = make_controller()
    hal = FailingHAL(ctl.sit_joints(), fail_after=30)
    loop, sup = _loop(hal)
    loop.start()
    try:
        assert loop.started.wait(5)
        deadline = time.monotonic() + 5
        while sup.state is not Lifecycle.ERROR and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sup.state is Lifecycle.ERROR and "servo 7" in sup.error
        ticks = loop.tick
        assert loop.submit("stop", {}, 0).result(5)[0] == "ok"  # still answering
        assert loop.tick > ticks
        outcome, message = loop.submit("stand", {}, 0).result(5)
        assert outcome == "rejected" and "error" in message
    finally:
        loop.stop()


def test_the_tick_does_not_grow_the_heap():
    ctl = make_controller()
    hal = MirrorHAL(ctl.sit_joints())
    loop, sup = _loop(hal)
    sup.apply("stand", {}, 0)
    now = time.monotonic_ns()

    def ticks(n):
        nonlocal now
        for _ in range(n):
            now += 10 * MS
            loop._tick(now, now, 10 * MS, time.monotonic_ns)
            if sup.ctl.state is RobotState.STANDING:
                sup.apply("walk", {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.02}, now)
            elif sup.ctl.state is RobotState.WALKING and sup.ctl.tick % 20 == 0:
                sup.apply("walk", {"vx": 0.01, "vy": 0.0, "yaw_rate": 0.02}, now)

    ticks(600)  # stand up, start walking, fill the controller's bounded swing history a bit
    gc.collect()
    before = len(gc.get_objects())
    ticks(3000)
    gc.collect()
    grown = len(gc.get_objects()) - before
    assert sup.ctl.state is RobotState.WALKING
    # The controller keeps a bounded history of its last 256 swings; nothing else may grow.
    assert grown < 600, f"{grown} objects more after 3000 ticks"


# --- the daemon as a subprocess --------------------------------------------------------------------------


def drain(sub, timeout_ms=200):
    out = []
    while sub.poll(timeout_ms):
        topic, payload = sub.recv_multipart()
        out.append((topic.decode(), msgpack.unpackb(payload)))
        timeout_ms = 50
    return out


def test_stand_walk_forward_turn_stop_sit(daemon, subscribe, walk_refresher):
    sub = subscribe(daemon.telemetry, ("state",))
    s = daemon.stand()
    lim = s["limits"]
    t_walk = daemon.status()["t"]
    with walk_refresher(daemon.command, vx=lim["vx"]) as walker:
        time.sleep(5.0)
        assert daemon.status()["robot"]["state"] == "walking"
    t_turn = daemon.status()["t"]
    with walk_refresher(daemon.command, yaw_rate=lim["yaw_rate"]) as turner:
        time.sleep(4.0)
    assert not walker.errors and not turner.errors
    daemon.call("stop")
    daemon.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing after stop")
    t_stop = daemon.status()["t"]
    reply = daemon.call("sit")
    assert reply["lifecycle"] == "stopping"
    s = daemon.wait_for(lambda s: s["lifecycle"] == "inactive", what="seated")
    assert s["robot"]["state"] == "sitting" and s["torque"] is False
    cost = s["estimator_update_us"]  # every leg swung, so every leg's updates were timed
    assert set(cost) == {"LF", "LM", "LR", "RF", "RM", "RR"}
    assert all(c["count"] > 0 and 0 <= c["p50_us"] <= c["p99_us"] <= c["max_us"] + 1 for c in cost.values())

    msgs = [m for topic, m in drain(sub) if m["type"] == "tick"]
    assert all(m["schema"] == "scarab-telemetry/1" for m in msgs)

    def pose_at(t):
        return min(msgs, key=lambda m: abs(m["t"] - t))["pose"]

    p0, p1, p2 = pose_at(t_walk), pose_at(t_turn), pose_at(t_stop)
    expected = POSE_GROUND_TRUTH if DAEMON_HAL == "emulator" else POSE_ODOMETRY
    assert p0["source"] == expected
    dx, dy = p1["position"][0] - p0["position"][0], p1["position"][1] - p0["position"][1]
    assert dx > 0.04 and abs(dy) < 0.5 * dx  # 5 s at ~2 cm/s: forward, not sideways
    turned = p2["yaw"] - p1["yaw"]
    assert turned > 0.1  # 4 s at ~0.07 rad/s, counter-clockwise
    walking = [m for m in msgs if t_walk < m["t"] < t_turn]
    assert walking and all(m["lifecycle"] == "active" for m in walking)
    # standing until the first walk command lands (t_walk is read just before it is sent), then
    # walking throughout: never back to standing while the commands keep coming
    states = [m["robot"]["state"] for m in walking]
    first = states.index("walking")
    assert set(states[:first]) <= {"standing"} and set(states[first:]) == {"walking"}, states
    leg = walking[-1]["legs"]["LF"]
    assert {"state", "contact", "measured", "goal", "expected", "error"} <= set(leg)
    assert walking[-1]["command"]["velocity"][0] > 0


def test_deadman_stops_a_walk_that_is_not_refreshed(daemon):
    daemon.stand()
    assert daemon.call("walk", vx=0.01)["robot"] == "walking"
    assert daemon.status()["robot"]["state"] == "walking"
    s = daemon.wait_for(lambda s: s["robot"]["state"] == "standing", timeout=10, what="deadman stop")
    assert s["counters"]["deadman_stops"] == 1 and s["lifecycle"] == "active"
    assert '"deadman_stop"' in daemon.log()


# Requests that are invalid by construction: the daemon must answer each with an error.
_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=20)
_int = st.integers(-(2**63), 2**64 - 1)  # what msgpack can encode
_scalar = st.one_of(st.none(), st.booleans(), _int, st.floats(), _text,
                    st.binary(max_size=20))
_anything = st.recursive(_scalar, lambda c: st.lists(c, max_size=4) | st.dictionaries(_text, c, max_size=4),
                         max_leaves=12)
_base = {"schema": proto.SCHEMA, "client": "fuzzer", "seq": 7, "cmd": "walk", "args": {"vx": 0.0}}
_bad_field = {
    "schema": _anything.filter(lambda v: v != proto.SCHEMA),
    "client": st.one_of(st.just(""), st.text(min_size=65, max_size=80), _int, st.binary(max_size=8), st.none()),
    "seq": st.one_of(st.integers(max_value=-1, min_value=-(2**63)), st.integers(2**63, 2**64 - 1), st.floats(),
                     _text, st.booleans(), st.none()),
    "cmd": st.one_of(_text.filter(lambda v: v not in proto.COMMANDS), _int, st.none(), st.binary(max_size=8)),
}


_NAMES = {"tripod", "wave", "pentapod", "adaptive", "regular", "threshold", "dynamic", "recommended"}


def _out_of_range(limit):
    return st.floats(min_value=limit * 1.01, max_value=1e300) | st.floats(min_value=-1e300, max_value=-limit * 1.01)


def garbage(limits):
    field_broken = st.sampled_from(sorted(_bad_field)).flatmap(
        lambda k: _bad_field[k].map(lambda v, k=k: {**_base, k: v}))
    field_missing = st.sampled_from(["schema", "client", "seq", "cmd"]).map(
        lambda k: {key: v for key, v in _base.items() if key != k})
    bad_number = st.one_of(_text, st.none(), st.booleans(), st.lists(st.floats(), max_size=2),
                           st.sampled_from([math.nan, math.inf, -math.inf]))
    axes = st.sampled_from(["vx", "vy", "yaw_rate"])
    walk_bad_type = st.tuples(axes, bad_number).map(lambda a: {**_base, "args": {a[0]: a[1]}})
    walk_too_fast = axes.flatmap(lambda a: _out_of_range(limits[a]).map(lambda v, a=a: {**_base, "args": {a: v}}))
    unknown_arg = _text.filter(lambda k: k not in ("vx", "vy", "yaw_rate")).map(
        lambda k: {**_base, "args": {k: 0.0}})
    bad_name = st.tuples(st.sampled_from(["gait", "mode", "estimator"]),
                         st.one_of(_text.filter(lambda t: t.strip().partition(":")[0] not in _NAMES), _int,
                                   st.none())).map(
        lambda a: {**_base, "cmd": a[0], "args": {"name": a[1]}})
    args_not_map = _anything.filter(lambda v: not isinstance(v, dict) and v is not None).map(
        lambda v: {**_base, "args": v})
    unknown_cmd = _text.filter(lambda c: c not in proto.COMMANDS).map(lambda c: {**_base, "cmd": c})
    maps = st.one_of(field_broken, field_missing, unknown_cmd, walk_bad_type, walk_too_fast, unknown_arg, bad_name,
                     args_not_map)
    payloads = st.one_of(
        maps.map(msgpack.packb),
        _anything.filter(lambda v: not isinstance(v, dict)).map(msgpack.packb),  # valid msgpack, not a map
        st.binary(min_size=1, max_size=200),  # garbage bytes
        st.integers(4097, 20000).map(lambda n: msgpack.packb({**_base, "pad": "x" * n})),  # oversized
        maps.map(lambda m: msgpack.packb(m) + b"\xc1"),  # trailing bytes
    )
    well_framed = payloads.map(lambda p: [b"", p])
    misframed = st.one_of(
        st.just([b""]),
        payloads.map(lambda p: [b"", b"", p]),
        st.lists(st.binary(max_size=10), min_size=2, max_size=5).filter(lambda f: f[0] != b""),
        st.lists(st.binary(max_size=10), min_size=3, max_size=5).map(lambda f: [b""] + f),
    )
    return st.one_of(well_framed, well_framed, well_framed, misframed)


CODES = {v for k, v in vars(proto.Code).items() if not k.startswith("_")}


def test_1000_garbage_requests_get_errors_and_the_robot_keeps_walking(daemon, walk_refresher):
    s = daemon.stand()
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(daemon.command)
    seen = {"n": 0, "codes": set()}

    @settings(max_examples=1000, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(garbage(s["limits"]))
    def send(frames):
        sock.send_multipart(frames)
        assert sock.poll(5000), f"no reply to {frames!r}"
        reply = msgpack.unpackb(sock.recv_multipart()[-1])
        assert reply["schema"] == proto.SCHEMA and reply["ok"] is False, (frames, reply)
        assert reply["error"]["code"] in CODES and reply["error"]["message"]
        seen["n"] += 1
        seen["codes"].add(reply["error"]["code"])

    try:
        with walk_refresher(daemon.command, vx=s["limits"]["vx"] / 2) as walker:
            send()
            status = daemon.status()
        assert seen["n"] >= 1000
        assert {"bad_frame", "bad_request", "unknown_command", "bad_args", "out_of_range"} <= seen["codes"]
        assert not walker.errors
        assert status["lifecycle"] == "active" and status["robot"]["state"] == "walking"
        assert status["counters"]["errors"] >= 1000 and daemon.proc.poll() is None
    finally:
        sock.close()


def test_sigterm_sits_down_turns_torque_off_and_exits_0(daemon, subscribe, walk_refresher):
    sub = subscribe(daemon.telemetry, ("event", "tick"))
    daemon.stand()
    with walk_refresher(daemon.command, vx=0.01):
        time.sleep(1.0)
        assert daemon.status()["robot"]["state"] == "walking"
    daemon.proc.send_signal(signal.SIGTERM)
    assert daemon.proc.wait(30) == 0
    msgs = drain(sub)
    events = [m for topic, m in msgs if topic == "event"]
    ticks = [m for topic, m in msgs if topic == "tick"]
    lifecycle = [(e["old"], e["new"], e.get("reason")) for e in events if e["event"] == "lifecycle"]
    assert ("active", "stopping", "shutdown") in lifecycle
    assert ("stopping", "inactive", "shutdown") in lifecycle
    assert events[-1]["event"] == "exit" and events[-1]["torque"] is False and events[-1]["code"] == 0
    torque_off = [i for i, e in enumerate(events) if e["event"] == "torque" and not e["enabled"]]
    stopping = next(i for i, e in enumerate(events) if e["event"] == "lifecycle" and e["new"] == "stopping")
    assert torque_off and torque_off[-1] > stopping
    states = [m["robot"]["state"] for m in ticks]
    assert "walking" in states and "sitting_down" in states
    assert ticks[-1]["robot"]["state"] == "sitting" and ticks[-1]["torque"] is False
    # Stopped walking with the feet down before sitting: no sitting_down tick while walking.
    first_sit = states.index("sitting_down")
    assert "walking" not in states[first_sit:]
    log = daemon.log()
    assert '"SIGTERM"' in log and '"exit"' in log


def test_a_second_daemon_on_the_same_endpoint_refuses_to_start(start_daemon):
    start_daemon(hal="mock")
    second = start_daemon(hal="mock", ready=False)
    assert second.proc.wait(30) == 1
    assert "already running" in second.log()


def _scarabd(*args, timeout=30):
    return subprocess.run([str(VENV_BIN / "scarabd"), *args], capture_output=True, text=True, timeout=timeout)


def test_bad_config_is_one_clear_line_and_exit_2(tmp_path):
    cfg = tmp_path / "scarabd.toml"
    cfg.write_text("[safety]\ndeadman_timeout_s = -1\n")
    r = _scarabd("--config", str(cfg))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "safety.deadman_timeout_s" in r.stderr and str(cfg) in r.stderr
    cfg.write_text("[gait]\ngait = 'gallop'\n")
    r = _scarabd("--config", str(cfg))
    assert r.returncode == 2 and "gait.gait" in r.stderr and "tripod" in r.stderr
    cfg.write_text("[hal]\nkindd = 'mock'\n")
    r = _scarabd("--config", str(cfg))
    assert r.returncode == 2 and "unknown key" in r.stderr


def test_non_loopback_binding_needs_allow_remote(tmp_path):
    r = _scarabd("--hal", "mock", "--command-endpoint", "tcp://0.0.0.0:5555",
                 "--telemetry-endpoint", f"ipc://{tmp_path}/t.ipc")
    assert r.returncode == 2 and "--allow-remote" in r.stderr and r.stderr.count("\n") == 1


@pytest.mark.parametrize("hal", ["mock"])
def test_the_mock_hal_daemon_walks_on_commanded_odometry(start_daemon, hal):
    d = start_daemon(hal=hal)
    d.stand()
    d.call("walk", vx=0.01)
    time.sleep(0.3)
    s = d.status()
    assert s["hal"] == "mock" and s["pose"]["source"] == POSE_ODOMETRY and s["pose"]["position"][0] > 0
    assert np.isfinite(s["loop"]["last_second"]["late_us"]["p50"])



def test_an_overrun_storm_sits_the_robot_down_and_one_slow_tick_does_not():
    ctl = make_controller()
    loop, sup = _loop(MirrorHAL(ctl.sit_joints()), max_consecutive_overruns=25)
    sup.apply("stand", {}, 0)
    for _ in range(24):
        loop._count_overrun(1)
    loop._count_overrun(0)  # a tick on time ends the streak
    assert sup.state is Lifecycle.ACTIVE and loop.stats.overruns == 24
    for _ in range(25):
        loop._count_overrun(2)
    assert sup.state is Lifecycle.STOPPING and sup.stop_reason == "overruns"
    names = [name for _, name, _ in loop.events.drain()]
    assert "overrun_stop" in names and names.count("overrun") == 2  # one event per streak
