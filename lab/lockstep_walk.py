"""Lockstep walks of the controller against the physics world, faster than real time.

`walk_in_world`: stand up, settle, walk along +x until `distance` is covered, the robot falls or
time runs out, stop and stand; it returns what happened, tick by tick. `run_walk` (what `scarab
walk` and the walking tests call) summarises it (distance, speed, touchdown detection against
ground truth, trunk tilt, falls, real-time factor); the contact benchmark
(experiments.cb_walk.scored_walk) scores every swing of it. The controller is the same object
the daemon steps in real time.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from estimator.registry import make_estimator
from lab.touchdowns import classify_swing, observable_contacts, summarize
from gait.contact import ContactEstimator
from gait.controller import Controller, RobotState, Velocity
from gait.robot import Robot, load_robot
from hal.emulator.terrain import parse_terrain
from hal.emulator.world import World
from hal.emulator.lockstep_hal import WorldLockstepHAL

SCHEMA = "scarab-walk/1"
FALL_TILT = math.radians(35.0)
SETTLE_TICKS = 50
STOP_TICKS = 2000  # at most, for the last frame to finish after the stop


@dataclass
class LockstepWalk:
    """The walk's controller and world (as they ended) and per-tick records (evaluation data,
    never controller input)."""

    ctl: Controller
    world: World
    velocity: Velocity  # the command, after the gait's clamp
    start_tick: int  # the last tick before walking
    walk_ticks: int
    walked: float  # m, trunk displacement in the ground plane
    fall: str | None
    wall_s: float
    contact: list = field(default_factory=list)  # (6,) ground truth, walking and stopping ticks
    tilt: list = field(default_factory=list)  # walking ticks
    goals: list = field(default_factory=list)  # (18,) every tick from the first, if recorded
    readings: list = field(default_factory=list)  # (18,) positions read, every tick from the first, if recorded
    contact_at_start: np.ndarray | None = None  # (6,) what touched in the last tick before walking

    def observable(self) -> np.ndarray:
        """Ground-truth contacts indexed by controller tick (tick numbers start at 1)."""
        during = np.zeros((self.ctl.tick + 1, 6), dtype=bool)
        during[self.start_tick + 1 : self.start_tick + 1 + len(self.contact)] = np.array(self.contact)
        return observable_contacts(during)

    def walking_swings(self) -> list:
        return [r for r in self.ctl.swings if r.start_tick > self.start_tick]


def walk_in_world(
    robot: Robot,
    estimator: ContactEstimator,
    *,
    terrain: str = "flat",
    seed: int = 0,
    distance: float = 1.0,
    gait: str = "tripod",
    mode: str = "adaptive",
    swing: str = "triangle",
    effects=(),
    speed: float | None = None,
    yaw_rate: float = 0.0,
    max_time: Callable[[float], float] | None = None,
    history: int = 256,
    record_goals: bool = False,
    record_readings: bool = False,
    progress: Callable[[float], None] | None = None,
    world_robot: Robot | None = None,
    variant=None,
) -> LockstepWalk:
    """speed None = the fastest the gait allows; max_time(vx) = seconds of walking allowed at the
    clamped forward speed vx (default: three times the nominal time, plus 10 s). The controller
    is told `robot`; the world is built from `world_robot` (default: the same) and `variant`
    (a test reality's structures), as a real robot differs from its description. record_goals /
    record_readings keep every tick's goals / read positions (`LockstepWalk.goals`, `.readings`)."""
    world = World(world_robot or robot, terrain=parse_terrain(terrain, seed), effects=effects, variant=variant)
    ctl = Controller(robot, estimator, gait=gait, mode=mode, swing=swing, history=history)
    hal = WorldLockstepHAL(world)
    goals_log: list = []
    readings_log: list = []
    wall0 = time.perf_counter()

    def tick() -> None:
        measured = hal.read().position
        if record_readings:
            readings_log.append(np.array(measured, dtype=float))
        goals = ctl.step(measured)
        if record_goals:
            goals_log.append(np.array(goals, dtype=float))
        hal.write(goals)

    world.reset(ctl.sit_joints(), body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
    hal.open()
    ctl.stand()
    while ctl.state is not RobotState.STANDING:
        tick()
    for _ in range(SETTLE_TICKS):
        tick()

    vmax = ctl.max_speed()
    v = ctl.walk(vmax if speed is None else min(speed, vmax), 0.0, yaw_rate)
    start = world.trunk_position().copy()
    start_tick = ctl.tick
    limit = max_time(v.vx) if max_time else 3.0 * distance / max(v.vx, 1e-3) + 10.0
    run = LockstepWalk(ctl, world, v, start_tick, 0, 0.0, None, 0.0, goals=goals_log, readings=readings_log,
                       contact_at_start=world.contacts().copy())
    while True:
        tick()
        run.contact.append(world.contacts().copy())
        tilt = world.trunk_tilt()
        run.tilt.append(tilt)
        pos = world.trunk_position()
        run.walked = float(np.hypot(*(pos - start)[:2]))
        t_walk = (ctl.tick - start_tick) * 0.01
        if tilt > FALL_TILT:
            run.fall = f"trunk tilted {math.degrees(tilt):.0f} deg at t={t_walk:.1f} s"
        elif world.trunk_on_ground():
            run.fall = f"trunk on the ground at t={t_walk:.1f} s"
        if run.fall or run.walked >= distance or t_walk >= limit:
            break
        if progress and ctl.tick % 500 == 0:
            progress(min(run.walked / distance, 1.0))
    run.walk_ticks = ctl.tick - start_tick
    ctl.stop()
    if not run.fall:
        for _ in range(STOP_TICKS):
            if ctl.state is RobotState.STANDING:
                break
            tick()
            run.contact.append(world.contacts().copy())
    run.wall_s = time.perf_counter() - wall0
    return run




@dataclass
class WalkConfig:
    terrain: str = "flat"
    gait: str = "tripod"
    mode: str = "adaptive"
    swing: str = "triangle"
    distance: float = 1.0
    seed: int = 0
    speed: float | None = None  # m/s; None = the fastest the gait allows
    yaw_rate: float = 0.0
    effects: tuple = ()
    max_time: float | None = None  # s of simulated walking; None = generous from the speed


def run_walk(
    cfg: WalkConfig,
    robot: Robot | None = None,
    estimator: ContactEstimator | None = None,
    progress: Callable[[float], None] | None = None,
) -> dict:
    robot = robot or load_robot()
    estimator = estimator or make_estimator("recommended", robot)
    max_time = (lambda vx: cfg.max_time) if cfg.max_time else None
    run = walk_in_world(robot, estimator, terrain=cfg.terrain, seed=cfg.seed, distance=cfg.distance, gait=cfg.gait,
                        mode=cfg.mode, swing=cfg.swing, effects=cfg.effects, speed=cfg.speed, yaw_rate=cfg.yaw_rate,
                        max_time=max_time, progress=progress)
    observable = run.observable()
    outcomes = [classify_swing(r, observable) for r in run.walking_swings()]
    tilt = np.array(run.tilt)
    sim_time, wall, walked, fell, walk_ticks, v = (run.world.time, run.wall_s, run.walked, run.fall,
                                                     run.walk_ticks, run.velocity)
    return {
        "schema": SCHEMA,
        "terrain": cfg.terrain,
        "gait": cfg.gait,
        "mode": cfg.mode,
        "swing": cfg.swing,
        "seed": cfg.seed,
        "estimator": getattr(estimator, "name", type(estimator).__name__),
        "effects": [str(e) for e in cfg.effects],
        "distance_target_m": cfg.distance,
        "distance_m": walked,
        "walk_time_s": walk_ticks * 0.01,
        "commanded_speed_m_s": v.vx,
        "mean_speed_m_s": walked / max(walk_ticks * 0.01, 1e-9),
        "reached": walked >= cfg.distance and fell is None,
        "fell": fell is not None,
        "fall": fell,
        "touchdowns": summarize(outcomes),
        "tilt_rad": {
            "mean": float(tilt.mean()) if len(tilt) else None,
            "p95": float(np.percentile(tilt, 95)) if len(tilt) else None,
            "max": float(tilt.max()) if len(tilt) else None,
        },
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "real_time_factor": sim_time / wall if wall > 0 else None,
    }
