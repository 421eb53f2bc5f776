"""Safety layers (scarabd.safety): the pure watches, the five-leg gait and the hold, then each
layer in the emulator: in-process lockstep runs of the real loop tick (fast), and the daemon as
a subprocess driven through ZeroMQ and `inject` (a servo overheats mid-walk, a servo dies, the
robot is lifted, the model raises). SIGTERM's sit-down is tests/test_daemon.py."""
from __future__ import annotations

import math
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from conftest import DAEMON_HAL, is_safety, messages_until
from gait.controller import CommandRejected, Controller, LegState, RobotState
from gait.patterns import gait_pattern, without_leg
from gait.robot import LEG_NAMES, load_robot
from scarabd.config import ConfigError, parse_config
from scarabd.safety import SafetyConfig, SafetyWatch, joint_name, parse_joint

ROBOT = load_robot()
N = 18
needs_world = pytest.mark.skipif(DAEMON_HAL != "emulator", reason="needs the MuJoCo emulator world")


def temps(**by_joint):
    t = np.full(N, 30.0)
    for name, value in by_joint.items():
        t[parse_joint(name.replace("_", "."))] = value
    return t


NO_LOAD, NO_SHUTDOWN = np.zeros(N), np.zeros(N, dtype=bool)


# --- the pure watches --------------------------------------------------------------------------------


def test_a_hot_servo_gets_less_torque_then_the_robot_sits_before_the_ax12_shuts_down():
    w = SafetyWatch(SafetyConfig(temperature_reduce_c=60, temperature_stop_c=66))
    assert w.on_health(temps(LF_femur=59), NO_LOAD, NO_SHUTDOWN, 0.1) == ()
    (a,) = w.on_health(temps(LF_femur=61), NO_LOAD, NO_SHUTDOWN, 0.1)
    assert (a.kind, a.fields["joint"], a.fields["temperature_c"], a.joint) == ("reduce_torque", "LF.femur", 61, 1)
    assert w.on_health(temps(LF_femur=62), NO_LOAD, NO_SHUTDOWN, 0.1) == ()  # announced once
    (a,) = w.on_health(temps(LF_femur=66.5), NO_LOAD, NO_SHUTDOWN, 0.1)
    assert a.kind == "sit_down" and a.fields["joint"] == "LF.femur" and a.fields["temperature_c"] == 66.5
    assert w.on_health(temps(LF_femur=67), NO_LOAD, NO_SHUTDOWN, 0.1) == ()
    (a,) = w.on_health(temps(LF_femur=50), NO_LOAD, NO_SHUTDOWN, 0.1)  # cooled: torque back
    assert a.kind == "restore_torque" and w.snapshot()["reduced"] == []
    assert w.actions == 3


def test_a_servo_pushing_its_limit_for_load_s_gets_less_torque_and_a_short_push_does_not():
    w = SafetyWatch(SafetyConfig(load_limit=0.9, load_s=1.0))
    load = np.zeros(N)
    load[parse_joint("RR.tibia")] = -0.95
    for _ in range(5):  # 0.5 s, then it lets go
        assert w.on_health(temps(), load, NO_SHUTDOWN, 0.1) == ()
    assert w.on_health(temps(), NO_LOAD, NO_SHUTDOWN, 0.1) == ()
    actions = [a for _ in range(11) for a in w.on_health(temps(), load, NO_SHUTDOWN, 0.1)]
    assert [(a.kind, a.fields["joint"], a.fields["reason"]) for a in actions] == [("reduce_torque", "RR.tibia", "load")]


def test_unknown_readings_trigger_nothing():
    w = SafetyWatch()
    assert w.on_health(np.full(N, np.nan), np.full(N, np.nan), NO_SHUTDOWN, 0.1) == ()


def test_a_lost_servo_stops_by_default_and_walks_on_five_legs_when_configured():
    (a,) = SafetyWatch().servos_failed([parse_joint("RM.tibia")], "servo lost")
    assert a.kind == "safe_stop" and a.fields["joints"] == ["RM.tibia"]

    w = SafetyWatch(SafetyConfig(on_servo_lost="five_legs"))
    (a,) = w.servos_failed([parse_joint("RM.tibia")], "servo lost")
    assert (a.kind, a.leg, a.fields["leg"]) == ("five_legs", LEG_NAMES.index("RM"), "RM")
    assert w.servos_failed([parse_joint("RM.femur")], "servo lost") == []  # same leg: already off
    (a,) = w.servos_failed([parse_joint("LF.coxa")], "alarm shutdown")
    assert a.kind == "safe_stop" and a.fields["reason"] == "second leg failed"


def test_two_legs_failing_at_once_stop_even_with_five_legs_configured():
    w = SafetyWatch(SafetyConfig(on_servo_lost="five_legs"))
    (a,) = w.servos_failed([parse_joint("LF.coxa"), parse_joint("RR.femur")], "servo lost")
    assert a.kind == "safe_stop"


def test_an_alarm_shutdown_in_health_counts_as_a_failed_servo():
    w = SafetyWatch(SafetyConfig(on_servo_lost="five_legs"))
    shut = np.zeros(N, dtype=bool)
    shut[parse_joint("LM.femur")] = True
    (a,) = w.on_health(temps(LM_femur=70), NO_LOAD, shut, 0.1)[-1:]
    assert a.kind == "five_legs" and a.fields["why"] == "alarm shutdown" and a.fields["leg"] == "LM"


def test_lifted_needs_lifted_s_of_unloaded_legs_and_landed_needs_landed_s_on_its_feet():
    from scarabd.trunk_state import TrunkReading

    on_its_feet, hanging = TrunkReading(0.85, 0.85, 0.0, 0.074, 6), TrunkReading(-0.25, 0.25, math.pi, 0.08, 6)
    w = SafetyWatch(SafetyConfig(lifted_s=0.2, landed_s=0.3), period_s=0.01)
    for _ in range(19):
        assert w.on_stance(-0.02, 6) == ()
    assert w.on_stance(0.3, 6) == ()  # one loaded tick resets the count
    for _ in range(19):
        assert w.on_stance(-0.02, 6) == ()
    (a,) = w.on_stance(-0.02, 6)
    assert a.kind == "lifted" and w.lifted
    assert all(w.on_trunk(hanging) == () for _ in range(100))  # still in the air
    for _ in range(29):
        assert w.on_trunk(on_its_feet) == ()
    (a,) = w.on_trunk(on_its_feet)
    assert a.kind == "landed" and not w.lifted


def test_stale_bus_data_stops_but_lost_servos_and_the_disabled_leg_do_not_count():
    w = SafetyWatch(SafetyConfig(stale_s=0.5, on_servo_lost="five_legs"), period_s=0.01)
    age, counted = np.zeros(N, dtype=np.int32), np.ones(N, dtype=bool)
    age[parse_joint("RM.tibia")], counted[parse_joint("RM.tibia")] = 500, False  # lost: its own layer
    assert w.on_ages(age, counted) == ()
    w.servos_failed([parse_joint("LF.coxa")], "servo lost")
    age[parse_joint("LF.femur")] = 500  # the disabled leg
    assert w.on_ages(age, counted) == ()
    age[parse_joint("RR.coxa")] = 50
    (a,) = w.on_ages(age, counted)
    assert a.kind == "safe_stop" and a.fields["reason"] == "stale bus data" and a.fields["joint"] == "RR.coxa"


def test_joint_names_round_trip_and_bad_names_are_clear():
    assert [parse_joint(joint_name(j)) for j in range(N)] == list(range(N))
    with pytest.raises(ValueError, match="LEG.JOINT"):
        parse_joint("LX.femur")


def test_safety_config_keys_are_validated():
    cfg = parse_config({"safety": {"on_servo_lost": "five_legs", "temperature_stop_c": 65}})
    assert cfg.safety_config().on_servo_lost == "five_legs" and cfg.safety_config().temperature_stop_c == 65
    with pytest.raises(ConfigError, match="on_servo_lost"):
        parse_config({"safety": {"on_servo_lost": "limp"}})
    with pytest.raises(ConfigError, match="temperature_reduce_c < temperature_stop_c"):
        parse_config({"safety": {"temperature_reduce_c": 64, "temperature_stop_c": 62}}).check()
    trunk = parse_config({"safety": {"flipped_support": -0.3, "tilt_limit_rad": 0.5, "flipped_torque": 0.7}})
    c = trunk.safety_config()
    assert (c.flipped_support, c.tilt_limit_rad, c.flipped_torque) == (-0.3, 0.5, 0.7)
    with pytest.raises(ConfigError, match="supported"):
        parse_config({"safety": {"supported": 3.0}})


# --- five legs and the hold in the pure controller --------------------------------------------------------


def test_the_five_leg_pattern_swings_each_remaining_leg_alone_once_per_cycle():
    rm = LEG_NAMES.index("RM")
    p = without_leg(gait_pattern("pentapod"), rm)
    assert all(len(f) == 1 for f in p.frames)
    assert sorted(k for f in p.frames for k in f) == [k for k in range(6) if k != rm]


def ideal_run(ctl, n, walk=None):
    """Ideal servos: measured = the last goals."""
    q = ctl.goals.copy()
    swung = set()
    for _ in range(n):
        if walk and ctl.state in (RobotState.STANDING, RobotState.WALKING):
            ctl.walk(walk, 0.0, 0.0)
        q = ctl.step(q).copy()
        swung |= {k for k, s in enumerate(ctl.leg_states) if s in (LegState.SWING_UP, LegState.SWING_DOWN)}
    return swung


def test_a_disabled_leg_never_swings_again_stays_tucked_and_the_gait_is_fixed():
    from estimator.threshold import ThresholdEstimator

    ctl = Controller(ROBOT, ThresholdEstimator())
    ctl.stand()
    ideal_run(ctl, 300)
    ideal_run(ctl, 100, walk=0.02)
    rm = LEG_NAMES.index("RM")
    ctl.disable_leg(rm)
    ideal_run(ctl, 400, walk=0.02)  # let the current frame end
    swung = ideal_run(ctl, 2000, walk=0.02)
    assert swung == {k for k in range(6) if k != rm}
    assert ctl.leg_states[rm] is LegState.OFF
    tucked = ctl.goals[3 * rm : 3 * rm + 3]
    foot = ctl.kin[rm].fk_body(tucked)
    assert foot[2] > ctl.stand_feet()[rm][2] + 0.5 * ROBOT.gait.swing_height  # up, off the ground
    with pytest.raises(CommandRejected, match="five legs"):
        ctl.set_gait("tripod")
    with pytest.raises(CommandRejected):
        ctl.disable_leg(0)


def test_hold_freezes_the_goals_and_release_stands_again():
    from estimator.threshold import ThresholdEstimator

    ctl = Controller(ROBOT, ThresholdEstimator())
    ctl.stand()
    ideal_run(ctl, 300)
    ideal_run(ctl, 37, walk=0.02)  # mid-swing
    ctl.hold()
    assert ctl.state is RobotState.HOLDING
    frozen = ctl.goals.copy()
    ideal_run(ctl, 50)
    assert np.array_equal(ctl.goals, frozen)
    with pytest.raises(CommandRejected):
        ctl.walk(0.02, 0.0, 0.0)
    ctl.release()
    ideal_run(ctl, 300)
    assert ctl.state is RobotState.STANDING
    np.testing.assert_allclose(ctl.goals, ctl._ik_all(ctl.stand_feet()), atol=1e-9)


# --- each layer in the emulator, in-process: the real loop tick against the world, in lockstep ----------


class Lockstep:
    """Supervisor + ControlLoop on the emulator world, ticked as fast as the CPU allows."""

    def __init__(self, terrain="flat", **safety):
        from estimator.registry import make_estimator
        from scarabd.lifecycle import Supervisor
        from scarabd.loop import ControlLoop
        from scarabd.hal_backends import open_hal
        from scarabd.telemetry import EventQueue

        make = lambda: Controller(ROBOT, make_estimator("threshold", ROBOT))  # noqa: E731
        self.hal = open_hal("emulator", ROBOT, make().sit_joints(), terrain=terrain, emulator_process=False)
        self.events = EventQueue(maxlen=100_000)
        self.sup = Supervisor(make, self.hal.torque, self.events.post, int(0.5e9))
        self.sup.configure_safety(SafetyConfig(**safety))
        self.sup.configure()
        self.loop = ControlLoop(self.hal, self.sup, self.events)
        self.now = time.monotonic_ns()
        self.seen: list = []

    def ticks(self, n, walk=None):
        for _ in range(n):
            self.now += 10_000_000
            if walk and self.sup.ctl.state in (RobotState.STANDING, RobotState.WALKING) and self.sup.state.value == "active":
                self.sup.apply("walk", {"vx": walk, "vy": 0.0, "yaw_rate": 0.0}, self.now)
            self.loop._tick(self.now, self.now, 10_000_000, time.monotonic_ns)
        self.seen += [(name, f) for _, name, f in self.events.drain()]

    def inject(self, fault, target="all", value=0.0):
        from scarabd.fault_injection import FaultContext, apply_fault

        return apply_fault(FaultContext(self.hal, self.sup, self.loop), {"fault": fault, "target": target, "value": value})

    def safety(self):
        return [f["action"] for name, f in self.seen if name == "safety"]

    def stand_and_walk(self, seconds, vx=0.05):
        self.sup.apply("stand", {}, self.now)
        self.ticks(250)
        self.ticks(int(seconds * 100), walk=vx)
        assert self.sup.ctl.state is RobotState.WALKING


@needs_world
def test_lockstep_a_dead_servo_on_five_legs_keeps_the_robot_up_and_walking():
    r = Lockstep(on_servo_lost="five_legs")
    r.stand_and_walk(3)
    r.inject("servo_dead", "RM.tibia")
    x0 = r.hal.world.trunk_position()[0]
    heights, tilts = [], []
    for _ in range(80):  # 8 s
        r.ticks(10, walk=0.05)
        heights.append(r.hal.world.trunk_position()[2])
        tilts.append(r.hal.world.trunk_tilt())
    assert r.safety() == ["five_legs"]
    assert r.sup.ctl.state is RobotState.WALKING and r.sup.ctl.disabled_leg == LEG_NAMES.index("RM")
    assert r.hal.world.trunk_position()[0] - x0 > 0.05  # still walking forward
    assert min(heights) > 0.06 and max(tilts) < math.radians(15) and not r.hal.world.trunk_on_ground()


@needs_world
def test_lockstep_the_ticks_lost_count_is_the_servos_servo_lost_announced():
    """A tick's `lost` counts the servos the supervisor counts as lost, the ones a servo_lost
    event names: zero while a servo answers (a slow bus's unanswered read is stale, not lost),
    one from the tick the event is posted on."""
    from scarabd.telemetry import tick_message

    r = Lockstep()
    r.stand_and_walk(1)
    r.loop.mailbox.drain()
    r.inject("servo_dead", "RM.tibia")
    counts, announced_at = [], None
    for _ in range(20):
        r.ticks(1, walk=0.05)
        counts += [tick_message(f, 0)["lost"] for f in r.loop.mailbox.drain()]
        if announced_at is None and any(name == "servo_lost" for name, _ in r.seen):
            announced_at = len(counts) - 1
    assert announced_at is not None and announced_at > 0
    assert set(counts[:announced_at]) == {0} and set(counts[announced_at:]) == {1}, counts


@needs_world
@pytest.mark.slow  # ~19 s: 40 s of walking, no false "lifted" from bumps under swinging legs
def test_lockstep_no_safety_action_on_a_long_walk_over_rough_terrain():
    r = Lockstep(terrain="rough")
    r.stand_and_walk(40)
    assert r.safety() == [] and r.sup.state.value == "active"


# --- each layer through the daemon: ZeroMQ and inject --------------------------------------------------------


def walking_daemon(start_daemon, *extra, config=None, tmp_path=None):
    args = ["--fault-injection", *extra]
    if config:
        path = tmp_path / "scarabd.toml"
        path.write_text(config)
        args += ["--config", str(path)]
    d = start_daemon(*args)
    d.stand()
    return d


@needs_world
def test_daemon_a_servo_overheating_mid_walk_gets_less_torque_then_the_robot_sits(start_daemon, subscribe, walk_refresher):
    d = walking_daemon(start_daemon)
    sub = subscribe(d.telemetry, ("event",))
    with walk_refresher(d.command, vx=0.02):
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        d.call("inject", fault="servo_overheat", target="LF.femur", value=62.0)
        seen = messages_until(sub, is_safety("reduce_torque"))
        reduce = seen[-1]
        assert reduce["joint"] == "LF.femur" and reduce["temperature_c"] >= 60 and reduce["applied"] is True
        assert d.status()["robot"]["state"] == "walking"  # reduced torque, still walking
        d.call("inject", fault="servo_overheat", target="LF.femur", value=68.0)
        seen = messages_until(sub, is_safety("sit_down"))
        assert seen[-1]["joint"] == "LF.femur" and 66 <= seen[-1]["temperature_c"] < 70
    s = d.wait_for(lambda s: s["lifecycle"] == "inactive", what="seated, torque off")
    assert s["torque"] is False
    assert '"safety"' in d.log() and "LF.femur" in d.log()  # a log line says what it saw


@needs_world
def test_daemon_a_dead_servo_stops_the_robot_safely_by_default(start_daemon, subscribe, walk_refresher):
    d = walking_daemon(start_daemon)
    sub = subscribe(d.telemetry, ("event",))
    with walk_refresher(d.command, vx=0.02):
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        d.call("inject", fault="servo_dead", target="RM.tibia")
        seen = messages_until(sub, is_safety("safe_stop"))
    assert any(m["event"] == "servo_lost" for m in seen)
    assert seen[-1]["joints"] == ["RM.tibia"] and seen[-1]["reason"] == "servo lost"
    d.wait_for(lambda s: s["lifecycle"] == "inactive" and s["torque"] is False, what="seated, torque off")
    refused = d.ctl("stand")
    assert refused.returncode != 0 and "RM.tibia" in refused.stderr  # the servo is still lost
    # the way back from the drill: the servo answers again, the daemon finds it, the robot stands
    cleared = d.call("inject", fault="clear", target="RM.tibia")
    assert any("RM.tibia" in line for line in cleared["cleared"]), cleared
    messages_until(sub, lambda m: m["event"] == "servo_found")
    d.stand()
    assert d.status()["robot"]["state"] == "standing"


@needs_world
def test_daemon_a_dead_servo_walks_on_five_legs_when_configured(start_daemon, subscribe, walk_refresher, tmp_path):
    d = walking_daemon(start_daemon, config='[safety]\non_servo_lost = "five_legs"\n',
                       tmp_path=tmp_path)
    sub = subscribe(d.telemetry, ("event",))
    ticks = subscribe(d.telemetry, ("state",))
    with walk_refresher(d.command, vx=0.02):
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        d.call("inject", fault="servo_dead", target="RM.tibia")
        seen = messages_until(sub, is_safety("five_legs"))
        assert seen[-1]["leg"] == "RM"
        time.sleep(4.0)
        msgs = []
        while ticks.poll(100):
            msgs.append(msgpack.unpackb(ticks.recv_multipart()[1]))
    late = msgs[len(msgs) // 2 :]
    odd = [(m["robot"]["state"], m["lifecycle"], m["safety"]) for m in late
           if m["robot"]["state"] != "walking" or m["lifecycle"] != "active"]
    assert late and not odd, odd[:3]
    odd = [(m["legs"]["RM"]["state"], m["safety"]) for m in late
           if m["legs"]["RM"]["state"] != "off" or m["safety"]["disabled_leg"] != "RM"]
    assert not odd, odd[:3]
    x = [m["pose"]["position"][0] for m in late]
    assert x[-1] > x[0]  # moving forward
    assert min(m["pose"]["position"][2] for m in late) > 0.06  # the trunk stays up
    assert max(m["pose"]["tilt"] for m in late) < math.radians(15)


@needs_world
def test_daemon_a_lifted_robot_stops_the_gait_holds_and_stands_when_set_down(start_daemon, subscribe, walk_refresher):
    d = walking_daemon(start_daemon)
    sub = subscribe(d.telemetry, ("event",))
    with walk_refresher(d.command, vx=0.02) as w:
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        d.call("inject", fault="lift", value=0.1)
        seen = messages_until(sub, is_safety("lifted"))
        assert seen[-1]["stance_legs"] == 6 and seen[-1]["stance_bend_rad"] < seen[-1]["threshold_rad"]
        d.wait_for(lambda s: s["robot"]["state"] == "holding", what="holding")
        with pytest.raises(Exception):
            d.call("walk", vx=0.02, vy=0.0, yaw_rate=0.0)  # no walking in the air
        d.call("inject", fault="lift", value=0.0)
        messages_until(sub, is_safety("landed"))
    d.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing again")
    assert d.status()["lifecycle"] == "active"
    assert w.errors  # the refresher's walks were refused while holding


@needs_world
def test_daemon_the_model_raising_falls_back_and_the_robot_keeps_walking(start_daemon, subscribe, walk_refresher):
    from scarabd.fault_injection import fault_names

    if "estimator_raise" not in fault_names():
        pytest.skip("estimator_raise (the guarded estimator) is not built yet")
    d = walking_daemon(start_daemon)
    sub = subscribe(d.telemetry, ("event",))
    with walk_refresher(d.command, vx=0.02):
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        d.call("inject", fault="estimator_raise", target="all")
        seen = messages_until(sub, lambda m: m["event"] == "estimator_fallback")
        time.sleep(1.0)
        s = d.status()
    assert s["lifecycle"] == "active" and s["robot"]["state"] == "walking"
    assert not any(m["event"] == "lifecycle" and m["new"] == "error" for m in seen)


# --- the supervisor carries the actions out ---------------------------------------------------------------


class HandTicked:
    """A Supervisor on ideal servos (measured = last goals), ticked by hand with what a HAL
    sample would say: the lifecycle's decisions from ok / misses / age alone."""

    def __init__(self, **safety):
        from estimator.threshold import ThresholdEstimator
        from scarabd.lifecycle import Supervisor
        from scarabd.telemetry import EventQueue

        self.events = EventQueue()
        self.sup = Supervisor(lambda: Controller(ROBOT, ThresholdEstimator()), lambda on: None, self.events.post,
                              int(0.5e9))
        if safety:
            self.sup.configure_safety(SafetyConfig(**safety))
        self.sup.configure()
        self.sup.watch_lifted = False  # these ideal servos carry no weight
        self.q, self.now = self.sup.ctl.sit_joints(), 0

    def tick(self, ok=None, misses=None, age=None):
        """One tick; the stale-data and lifted watches run only when an `age` is given."""
        self.now += 10_000_000
        ok = np.ones(N, dtype=bool) if ok is None else ok
        self.sup.joints_lost(ok, misses)
        if age is not None:
            self.sup.watch(SimpleNamespace(position=self.q, age=age, ok=ok, misses=misses))
        goals = self.sup.step(self.now, self.q)
        if goals is not None:
            self.q = goals.copy()

    def named(self, name):
        return [f for _, n, f in self.events.drain() if n == name]


def test_after_a_safety_stop_the_robot_stands_only_once_the_servo_answers_and_the_watch_rearms():
    from scarabd.lifecycle import LOST_AFTER_READS, Lifecycle

    r = HandTicked()
    sup = r.sup

    def run(n, ok=None):
        for _ in range(n):
            r.tick(ok)

    def lose_a_servo():
        ok = np.ones(N, dtype=bool)
        ok[parse_joint("LR.coxa")] = False
        run(LOST_AFTER_READS, ok)
        return ok

    def safety_actions():
        return [f["action"] for f in r.named("safety")]

    sup.apply("stand", {}, r.now)
    run(300)
    ok = lose_a_servo()
    assert safety_actions() == ["safe_stop"] and sup.state is Lifecycle.STOPPING
    run(400, ok)
    assert sup.state is Lifecycle.INACTIVE
    with pytest.raises(CommandRejected, match="LR.coxa lost"):
        sup.apply("stand", {}, r.now)
    run(1)  # it answers again
    sup.apply("stand", {}, r.now)
    run(300)
    lose_a_servo()
    assert safety_actions() == ["safe_stop"]  # decided again, not swallowed by the first stop


def test_the_telemetry_snapshot_follows_every_decision():
    w = SafetyWatch(SafetyConfig(on_servo_lost="five_legs"))
    assert w.snapshot()["disabled_leg"] is None and w.snapshot() is w.snapshot()  # cached
    w.servos_failed([parse_joint("RM.tibia")], "servo lost")
    assert w.snapshot()["disabled_leg"] == "RM" and w.snapshot()["actions"] == 1
    w.on_health(temps(LF_femur=61), NO_LOAD, NO_SHUTDOWN, 0.1)
    assert w.snapshot()["reduced"] == ["LF.femur"]
    for _ in range(30):
        w.on_stance(-0.1, 5)
    assert w.snapshot()["lifted"] is True and w.snapshot()["actions"] == 3


def test_health_records_fill_the_watch_arrays_and_unknown_values_are_nan():
    from types import SimpleNamespace

    from scarabd.safety import health_arrays

    records = [SimpleNamespace(temperature=40 + j, load=0.1, shutdown=j == 4) for j in range(N)]
    records[7] = SimpleNamespace(temperature=None, load=None, shutdown=False)  # not read yet
    t, load, shut = np.zeros(N), np.zeros(N), np.zeros(N, dtype=bool)
    health_arrays(records, t, load, shut)
    assert t[0] == 40 and math.isnan(t[7]) and math.isnan(load[7]) and shut[4] and shut.sum() == 1


@needs_world
@pytest.mark.slow  # ~8-13 s: 1800 emulator ticks
def test_the_safety_watches_do_not_grow_the_heap_on_the_emulator():
    import gc

    r = Lockstep()
    r.stand_and_walk(3)
    gc.collect()
    before = len(gc.get_objects())
    r.ticks(1500, walk=0.05)
    r.events.drain()
    r.seen.clear()
    gc.collect()
    grown = len(gc.get_objects()) - before
    # the controller's bounded swing history may fill a little; the watches add nothing
    assert grown < 600, f"{grown} objects more after 1500 ticks"


def test_a_servo_is_lost_after_failed_reads_in_a_row_not_after_ticks_without_a_fresh_value():
    """On the Dynamixel bus a stance joint is read every few ticks: after one dropped reply it
    stays not-ok until its next read. That is not a dead servo (the soak saw one "lost" servo
    and a safe stop every ~16 s at 1 % faults when ticks were counted); failed reads in a row
    (JointSample.misses) are."""
    from scarabd.lifecycle import LOST_AFTER_READS, Lifecycle

    r = HandTicked()
    j = parse_joint("LM.femur")

    def run(n, ok_j=True, misses_j=0):
        ok, misses = np.ones(N, dtype=bool), np.zeros(N, dtype=np.int32)
        ok[j], misses[j] = ok_j, misses_j
        for _ in range(n):
            r.tick(ok, misses)

    r.sup.apply("stand", {}, r.now)
    run(300)
    run(3 * LOST_AFTER_READS, ok_j=False, misses_j=1)  # one dropped reply, then a long wait for the next read
    assert r.named("servo_lost") == [] and r.sup.state is Lifecycle.ACTIVE
    run(1, ok_j=False, misses_j=LOST_AFTER_READS)  # it really stopped answering
    lost = r.named("servo_lost")
    assert [f["joints"] for f in lost] == [[j]] and r.sup.state is Lifecycle.STOPPING


def test_a_joint_whose_reads_fail_without_counting_as_lost_still_stops_on_stale_data():
    """A read the Dynamixel HAL's tick limit cuts short leaves the joint not-ok with no miss
    counted (its silence proves nothing). Such a joint is neither lost nor fresh: once its value
    is stale_s old the robot stops, as for any other stale joint."""
    from scarabd.lifecycle import Lifecycle

    r = HandTicked(stale_s=0.5)
    j = parse_joint("RF.coxa")
    r.sup.apply("stand", {}, r.now)
    for k in range(400):
        age, ok = np.zeros(N, dtype=np.int32), np.ones(N, dtype=bool)
        age[j], ok[j] = max(0, k - 300), k < 300  # from tick 300 on: every read of RF.coxa cut short
        r.tick(ok, np.zeros(N, dtype=np.int32), age)
        if r.sup.state is not Lifecycle.ACTIVE:
            break
    safety = r.named("safety")
    assert [(f["action"], f.get("reason"), f.get("joint")) for f in safety] == [("safe_stop", "stale bus data", "RF.coxa")]
    assert 349 <= k <= 351  # after stale_s = 50 ticks without a fresh value
