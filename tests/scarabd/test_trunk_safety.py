"""The trunk's state as a safety layer, on the emulator world: the lift drill (a hand picks the
robot up, holds it, sets it down; it stands again), a robot turned over (seen from its legs,
held softly, `stand` and `walk` refused, standing again once righted), tilted past the limit,
legs too weak to carry it, and no false alarm walking over rough ground. In-process lockstep
runs of the real loop tick first, then the daemon driven through `inject` as a user would.

The world's ground truth (trunk tilt, position) is only read here, to check what happened;
the daemon sees nothing but its joints (docs/design/trunk-safety.md)."""
from __future__ import annotations

import math
import time

import pytest

from conftest import DAEMON_HAL, is_safety, messages_until
from gait.controller import CommandRejected, Controller, RobotState
from gait.robot import load_robot
from scarabd.safety import SafetyConfig

ROBOT = load_robot()
needs_world = pytest.mark.skipif(DAEMON_HAL != "emulator", reason="needs the MuJoCo emulator world")
ROUGH_SPOT = (1.8, -0.3, 0.7)  # x, y, yaw: bumps under every foot (the start is a flat clearing)
FLIP_SEEN_WITHIN_TICKS = 50  # issue 19: a flipped robot is seen within 0.5 s


class WorldRun:
    """Supervisor + ControlLoop on the emulator world, ticked in lockstep as fast as the CPU allows."""

    def __init__(self, terrain: str = "flat", at: tuple | None = None, effects: tuple[str, ...] = ()):
        from estimator.registry import make_estimator
        from scarabd.hal_backends import open_hal
        from scarabd.lifecycle import Supervisor
        from scarabd.loop import ControlLoop
        from scarabd.telemetry import EventQueue

        make = lambda: Controller(ROBOT, make_estimator("threshold", ROBOT))  # noqa: E731
        if effects:  # the daemon's world (seated_world) with leg modifications (DESIGN 5.3)
            from hal.emulator.effects import parse_effect
            from hal.emulator.lockstep_hal import WorldLockstepHAL
            from hal.emulator.realtime_hal import WorldRealtimeHAL
            from hal.emulator.terrain import parse_terrain
            from hal.emulator.world import World

            world = World(ROBOT, terrain=parse_terrain(terrain, 0), effects=[parse_effect(e) for e in effects])
            world.reset(make().sit_joints(), body_height=ROBOT.gait.sit_height + ROBOT.foot_radius + 0.002)
            self.hal = WorldRealtimeHAL(WorldLockstepHAL(world, dt=0.01))
            self.hal.open()
        else:
            self.hal = open_hal("emulator", ROBOT, make().sit_joints(), terrain=terrain, emulator_process=False)
        self.world = self.hal.world
        if at is not None:  # seated there, then picked up and set down on the ground
            x, y, yaw = at
            self.world.reset(make().sit_joints(), body_height=0.3, body_xy=(x, y), yaw=yaw)
            self.world.lift(0.001)
            self.world.lift(0.0)
        self.events = EventQueue(maxlen=100_000)
        self.sup = Supervisor(make, self.hal.torque, self.events.post, int(0.5e9))
        self.sup.configure()
        self.loop = ControlLoop(self.hal, self.sup, self.events)
        self.now = time.monotonic_ns()
        self.seen: list = []
        self.walks_refused: list[str] = []

    def ticks(self, n: int, walk: float | None = None) -> None:
        """n ticks; with `walk`, a walk command each tick (as a teleop refreshes its deadman)."""
        for _ in range(n):
            self.now += 10_000_000
            if walk and self.sup.ctl.state in (RobotState.STANDING, RobotState.WALKING):
                try:
                    self.sup.apply("walk", {"vx": walk, "vy": 0.0, "yaw_rate": 0.0}, self.now)
                except CommandRejected as exc:
                    self.walks_refused.append(str(exc))
            self.loop._tick(self.now, self.now, 10_000_000, time.monotonic_ns)
        self.seen += [(name, f) for _, name, f in self.events.drain()]

    def stand(self) -> None:
        self.sup.apply("stand", {}, self.now)
        self.ticks(300)
        assert self.sup.ctl.state is RobotState.STANDING

    def inject(self, fault: str, value: float = 0.0) -> dict:
        from scarabd.fault_injection import FaultContext, apply_fault

        args = {"fault": fault, "target": "all", "value": value}
        return apply_fault(FaultContext(self.hal, self.sup, self.loop), args)

    def safety(self) -> list[dict]:
        return [f for name, f in self.seen if name == "safety"]

    def actions(self) -> list[str]:
        return [f["action"] for f in self.safety()]

    def tilt_each_tick(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            self.ticks(1)
            out.append(self.world.trunk_tilt())
        return out

    def set_slope(self, angle: float, ticks: int = 100, walk: float | None = None) -> None:
        """Gravity turned `angle` about the world y axis over `ticks`: as if the floor tipped."""
        g = self.world.model.opt.gravity
        start = math.atan2(g[0], -g[2])
        for k in range(1, ticks + 1):
            a = start + (angle - start) * k / ticks
            g[:] = (9.81 * math.sin(a), 0.0, -9.81 * math.cos(a))
            self.ticks(1, walk=walk)


def refused(sup, cmd: str, args: dict | None = None) -> str:
    with pytest.raises(CommandRejected) as exc:
        sup.apply(cmd, args or {}, 0)
    return str(exc.value)


WALK = {"vx": 0.02, "vy": 0.0, "yaw_rate": 0.0}


@needs_world
def test_lockstep_the_lift_drill_on_rough_ground_holds_it_level_and_it_stands_again():
    r = WorldRun("rough", at=ROUGH_SPOT)
    r.stand()
    picked_up_at = r.world.trunk_tilt()
    r.inject("lift", value=0.1)
    held = r.tilt_each_tick(500)
    assert r.actions() == ["lifted"] and r.sup.ctl.state is RobotState.HOLDING
    # held the way it was picked up: the old push under the trunk's centre toppled it
    assert max(abs(t - picked_up_at) for t in held) < 0.02
    assert "carry no weight" in refused(r.sup, "stand")
    assert "carry no weight" in refused(r.sup, "walk", WALK)
    r.inject("lift", value=0.0)
    r.ticks(400)
    assert r.actions() == ["lifted", "landed"]
    assert r.sup.ctl.state is RobotState.STANDING and r.world.trunk_tilt() < 0.1
    r.sup.apply("walk", WALK, r.now)  # and it may walk again


@needs_world
def test_lockstep_a_robot_turned_over_is_held_softly_refuses_stand_and_walk_and_stands_once_righted():
    r = WorldRun("flat")
    r.stand()
    at = r.inject("flip")["ctl_tick"]
    assert r.world.trunk_tilt() > 3.0  # on its back (ground truth, for the test only)
    r.ticks(FLIP_SEEN_WITHIN_TICKS)
    (off_its_feet,) = r.safety()  # its legs carry no weight: that much is plain at once
    assert off_its_feet["ctl_tick"] - at <= FLIP_SEEN_WITHIN_TICKS and r.sup.ctl.state is RobotState.HOLDING
    assert "on its feet" in refused(r.sup, "stand")
    r.ticks(300)  # and the ground pressing its knees says which way up it lies
    (flipped,) = [f for f in r.safety() if f["action"] == "flipped"]
    assert flipped["support"] <= flipped["threshold"] < 0 and flipped["applied"] is True
    assert r.sup.safety_state()["trunk"] == "flipped"
    limit = ROBOT.servo.torque_limit
    assert (r.world.servos.torque_limit == round(limit * flipped["torque_fraction"])).all()  # a soft hold
    assert "upside down" in refused(r.sup, "stand")
    assert "upside down" in refused(r.sup, "walk", WALK)
    r.inject("flip")  # turned back over, onto its feet
    r.ticks(400)
    assert r.actions()[-1] == "righted" and r.sup.ctl.state is RobotState.STANDING
    assert (r.world.servos.torque_limit == limit).all()
    assert r.world.trunk_tilt() < 0.1


@needs_world
def test_lockstep_a_robot_set_down_on_its_back_from_the_hand_never_stands_up_by_itself():
    """The issue's sequence: lifted, turned over in the hand, set down; then `stand`."""
    r = WorldRun("rough")
    r.stand()
    r.inject("lift", value=0.1)
    r.ticks(100)
    r.inject("flip")  # set down on its back
    r.ticks(500)
    assert "landed" not in r.actions() and r.sup.ctl.state is RobotState.HOLDING
    assert r.sup.safety_state()["trunk"] in ("lifted", "flipped")  # which: docs/design/trunk-safety.md
    assert "on its feet" in refused(r.sup, "stand")
    assert r.world.trunk_tilt() > 3.0


# A rubber band on LF's femur pulling it down (DESIGN 5.3 `spring`, the seed's rubber(f)): hanging,
# that femur bends as if the ground pressed its knee, and the lifted robot's support read at or
# below flipped_support for 0.3 s: `flipped`, and `calibrate` refused (docs/design/trunk-safety.md)
FEMUR_BAND = "spring:LF.femur:0.2,-1.0"
STRONG_FEMUR_BAND = "spring:LF.femur:0.5,-1.0"  # support -0.78 to -0.58 while it hangs


@needs_world
@pytest.mark.parametrize("terrain, at", [("flat", None), ("rough", ROUGH_SPOT)])
def test_lockstep_a_rubber_band_on_a_hanging_femur_reads_lifted_not_flipped_and_it_lands(terrain, at):
    r = WorldRun(terrain, at=at, effects=(FEMUR_BAND,))
    r.stand()
    r.inject("lift", value=0.1)
    r.ticks(400)
    assert r.actions() == ["lifted"] and r.sup.safety_state()["trunk"] == "lifted"
    assert "carry no weight" in refused(r.sup, "stand")  # held all the same
    assert r.world.trunk_tilt() < 0.1  # the right way up (ground truth)
    r.inject("lift", value=0.0)
    r.ticks(400)
    assert r.actions() == ["lifted", "landed"] and r.sup.ctl.state is RobotState.STANDING


@needs_world
def test_lockstep_a_strong_band_pulling_one_femur_past_the_flipped_threshold_still_reads_lifted():
    """0.5 N*m/rad: LF's pull alone is 0.5 of the robot's weight; the other legs hang. (Set down,
    this band also takes half the weight off the stance reading, and the robot is not seen on
    its feet: it keeps holding, docs/design/trunk-safety.md.)"""
    r = WorldRun("flat", effects=(STRONG_FEMUR_BAND,))
    r.stand()
    readings = []
    read = r.sup.trunk_sensor.read
    r.sup.trunk_sensor.read = lambda *a: readings.append(read(*a)) or readings[-1]
    r.inject("lift", value=0.1)
    r.ticks(400)
    # past flipped_support (-0.5) on every reading, by a margin (-0.58 at most)
    assert max(x.support for x in readings[-300:]) < SafetyConfig().flipped_support - 0.05
    assert r.actions() == ["lifted"] and r.sup.safety_state()["trunk"] == "lifted"


@needs_world
def test_lockstep_a_robot_with_a_femur_band_turned_over_still_reads_flipped():
    r = WorldRun("flat", effects=(FEMUR_BAND,))
    r.stand()
    r.inject("flip")
    r.ticks(FLIP_SEEN_WITHIN_TICKS + 300)
    assert r.world.trunk_tilt() > 3.0
    (flipped,) = [f for f in r.safety() if f["action"] == "flipped"]
    assert flipped["support"] <= flipped["threshold"] and flipped["third_pressed"] <= flipped["threshold"] / 6
    assert r.sup.safety_state()["trunk"] == "flipped" and "upside down" in refused(r.sup, "stand")


@needs_world
def test_lockstep_tilted_past_the_limit_it_stops_walking_until_level_again():
    r = WorldRun("flat")
    r.stand()
    r.set_slope(0.45, walk=0.02)  # 26 degrees: steep, within the limit
    r.ticks(300, walk=0.02)
    assert r.actions() == [] and r.sup.ctl.state is RobotState.WALKING
    r.set_slope(0.8, walk=0.02)  # 46 degrees
    r.ticks(300, walk=0.02)
    (tilted,) = r.safety()
    assert tilted["action"] == "tilted" and tilted["tilt_rad"] > 0.6
    assert r.sup.ctl.state is RobotState.STANDING  # all feet put down, not frozen mid-step
    assert r.walks_refused and "tilted" in r.walks_refused[-1]
    r.sup.apply("stand", {}, r.now)  # standing is fine
    r.set_slope(0.0)
    r.ticks(100)
    assert r.actions()[-1] == "level"
    r.ticks(50, walk=0.02)
    assert r.sup.ctl.state is RobotState.WALKING


@needs_world
def test_lockstep_legs_too_weak_to_carry_it_leave_it_on_its_belly_and_it_sits_down():
    r = WorldRun("flat")
    r.stand()
    for joint in range(18):  # a sagging supply, say: the daemon did not lower these itself
        r.hal.limit_torque(joint, 0.05)
    r.ticks(300)
    assert r.actions()[:1] == ["on_belly"]
    r.ticks(400)
    assert r.sup.state.value == "inactive" and r.sup.torque_on is False


@needs_world
def test_lockstep_walking_over_rough_ground_never_trips_the_trunk_watch():
    """20 s on bumps under every foot (about 4 s to run); the 40 s walk of test_safety.py is the soak."""
    r = WorldRun("rough", at=(1.0, 0.3, 0.0))
    r.stand()
    x0 = r.world.trunk_position()[0]
    r.ticks(2000, walk=0.05)
    assert r.actions() == [] and r.sup.safety_state()["trunk"] == "upright"
    assert r.sup.ctl.state is RobotState.WALKING and r.world.trunk_position()[0] - x0 > 0.2


# --- through the daemon, as the user did --------------------------------------------------------


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.returncode != 0 and len(lines) == 1 and "Traceback" not in lines[0], result.stderr
    return lines[0]


@needs_world
def test_daemon_the_lift_drill_on_rough_terrain_lifted_held_set_down_and_standing_again(start_daemon, subscribe):
    d = start_daemon("--terrain", "rough", "--fault-injection")
    sub = subscribe(d.telemetry, ("event",))
    d.stand()
    d.call("inject", fault="lift", value=0.1)
    messages_until(sub, is_safety("lifted"), timeout=15.0)
    d.wait_for(lambda s: s["robot"]["state"] == "holding", what="holding")
    time.sleep(2.0)  # the old lift had tipped it over by now
    assert d.status()["pose"]["tilt"] < 0.05
    assert "carry no weight" in one_line(d.ctl("stand"))
    d.call("inject", fault="lift", value=0.0)
    messages_until(sub, is_safety("landed"), timeout=15.0)
    s = d.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing again")
    assert s["lifecycle"] == "active" and s["pose"]["tilt"] < 0.1


@needs_world
def test_daemon_a_robot_turned_over_is_seen_within_50_ticks_and_refuses_stand(start_daemon, subscribe):
    d = start_daemon("--terrain", "rough", "--fault-injection")
    events = subscribe(d.telemetry, ("event",))
    ticks = subscribe(d.telemetry, ("state",))
    d.stand()
    at = d.call("inject", fault="flip")["ctl_tick"]
    first = messages_until(events, lambda m: m["event"] == "safety", timeout=15.0)[-1]
    assert first["action"] in ("lifted", "flipped") and first["ctl_tick"] - at <= FLIP_SEEN_WITHIN_TICKS
    assert "on its feet" in one_line(d.ctl("stand"))
    messages_until(events, is_safety("flipped"), timeout=15.0)
    line = one_line(d.ctl("stand"))
    assert "upside down" in line and "set it on its feet" in line
    # the ticks say so too
    tick = messages_until(ticks, lambda m: m["safety"]["trunk"] == "flipped", timeout=15.0)[-1]
    assert tick["robot"]["state"] == "holding"
    d.call("inject", fault="flip")  # righted
    messages_until(events, is_safety("righted"), timeout=15.0)
    d.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing once righted")
    assert d.status()["pose"]["tilt"] < 0.1
