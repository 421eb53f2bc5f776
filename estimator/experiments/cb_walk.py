"""Contact benchmark: a scored lockstep walk that keeps what `scarab walk` summarises away.

Like `scarabd.simulation.run_walk` (stand, settle, walk along +x, score swings against the
world's ground truth), but it returns each swing's outcome, how far the commanded foot travelled
past its first contact, and the time spent in the estimator, which the benchmark needs for
latency distributions, late detections in millimetres and prediction time. It lives here, not in
`scarabd`, because `estimator` may not import the process room; the walk itself is the same
Controller against the same World.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from estimator.experiments.cb_metrics import Scored
from estimator.touchdowns import classify_swing, observable_contacts
from gait.contact import ContactEstimator, Estimate
from gait.controller import Controller, RobotState
from gait.kinematics import robot_kinematics
from gait.robot import Robot
from hal.emulator.terrain import parse_terrain
from hal.emulator.world import World
from hal.mock import MockHAL

FALL_TILT = math.radians(35.0)  # as scarab walk


class TimedEstimator:
    """Wraps an estimator and accumulates the time of its `update` calls (one leg, one tick)."""

    def __init__(self, inner: ContactEstimator):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.calls = 0
        self.seconds = 0.0

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        self.inner.start_swing(leg, measured, goal)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        t0 = time.perf_counter()
        est = self.inner.update(leg, goal, measured, checking)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return est


@dataclass(frozen=True)
class WalkResult:
    swings: list[Scored]  # push_m: commanded foot travel past first contact (detections)
    distance_m: float
    walk_seconds: float  # simulated
    fell: str | None
    update_calls: int
    update_seconds: float


def commanded_push(goals: np.ndarray, kin, ground_tick: int, end_tick: int) -> float:
    """Largest distance (m) of the commanded foot from where it was commanded when the contact
    began, over the goals sent from then until the detection. goals: (T, 3) joint goals of one
    leg indexed by controller tick (goals[k] sent in tick k). The contact observable at
    `ground_tick` began during tick ground_tick - 1, under the goal sent in that tick."""
    a = max(ground_tick - 1, 0)
    b = max(end_tick, a + 1)  # goals sent up to end_tick - 1 moved the leg before it stopped
    feet = np.array([kin.fk(q) for q in goals[a:b]])
    return float(np.linalg.norm(feet - feet[0], axis=1).max()) if len(feet) else 0.0


def scored_walk(robot: Robot, estimator: ContactEstimator, *, terrain: str, seed: int, distance: float,
                gait: str = "tripod", swing: str = "triangle", effects=(), progress=None) -> WalkResult:
    """Walk `distance` m with `estimator` deciding every touchdown; every swing scored."""
    timed = TimedEstimator(estimator)
    world = World(robot, terrain=parse_terrain(terrain, seed), effects=effects)
    ctl = Controller(robot, timed, gait=gait, mode="adaptive", swing=swing, history=1_000_000)
    hal = MockHAL(world)
    goals_log: list[np.ndarray] = []

    def tick() -> None:
        goals = ctl.step(hal.read().position)
        goals_log.append(np.array(goals, dtype=float))
        hal.write(goals)

    world.reset(ctl.sit_joints(), body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
    hal.open()
    ctl.stand()
    while ctl.state is not RobotState.STANDING:
        tick()
    for _ in range(50):
        tick()
    v = ctl.walk(ctl.max_speed(), 0.0, 0.0)
    start = world.trunk_position().copy()
    start_tick = ctl.tick
    # an estimator that stops legs early walks slowly; past twice the nominal time it has shown that
    max_time = 2.0 * distance / max(v.vx, 1e-3) + 5.0
    contact_during: list[np.ndarray] = []
    fell, walked = None, 0.0
    while True:
        tick()
        contact_during.append(world.contacts().copy())
        walked = float(np.hypot(*(world.trunk_position() - start)[:2]))
        t_walk = (ctl.tick - start_tick) * 0.01
        tilt = world.trunk_tilt()
        if tilt > FALL_TILT:
            fell = f"trunk tilted {math.degrees(tilt):.0f} deg at t={t_walk:.1f} s"
        elif world.trunk_on_ground():
            fell = f"trunk on the ground at t={t_walk:.1f} s"
        if fell or walked >= distance or t_walk >= max_time:
            break
        if progress and ctl.tick % 500 == 0:
            progress(min(walked / distance, 1.0))
    walk_ticks = ctl.tick - start_tick
    ctl.stop()
    if not fell:
        for _ in range(2000):
            if ctl.state is RobotState.STANDING:
                break
            tick()
            contact_during.append(world.contacts().copy())

    during = np.zeros((ctl.tick + 1, 6), dtype=bool)
    during[start_tick + 1 : start_tick + 1 + len(contact_during)] = np.array(contact_during)
    observable = observable_contacts(during)
    goals = np.zeros((ctl.tick + 1, 18))
    goals[1:] = np.array(goals_log)  # tick numbers start at 1
    kin = robot_kinematics(robot)
    scored = []
    for rec in (r for r in ctl.swings if r.start_tick > start_tick):
        out = classify_swing(rec, observable)
        push = None
        if out.latency is not None:
            push = commanded_push(goals[:, 3 * rec.leg : 3 * rec.leg + 3], kin[rec.leg], out.ground_tick, rec.end_tick)
        scored.append(Scored(out, push))
    return WalkResult(scored, walked, walk_ticks * 0.01, fell, timed.calls, timed.seconds)
