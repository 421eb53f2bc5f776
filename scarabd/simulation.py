"""Lockstep runs of the controller against the physics world, faster than real time.

`run_walk` is what `scarab walk` and the walking tests call: stand up, walk a distance along
+x, stop, and score it (distance, speed, touchdown detection against ground truth, trunk tilt,
falls, real-time factor). The controller is the same object the daemon steps in real time.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from estimator.registry import make_estimator
from estimator.touchdowns import classify_swing, observable_contacts, summarize
from gait.contact import ContactEstimator
from gait.controller import Controller, RobotState
from gait.robot import Robot, load_robot
from hal.emulator.terrain import parse_terrain
from hal.emulator.world import World
from hal.mock import MockHAL

SCHEMA = "scarab-walk/1"
FALL_TILT = math.radians(35.0)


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


@dataclass
class WalkTrace:
    """Per-tick records of the walking phase (evaluation data, not controller input)."""

    contact: list = field(default_factory=list)  # (6,) ground-truth contact during the tick
    tilt: list = field(default_factory=list)
    position: list = field(default_factory=list)


def _tick(ctl: Controller, hal: MockHAL) -> None:
    sample = hal.read()
    hal.write(ctl.step(sample.position))


def run_walk(
    cfg: WalkConfig,
    robot: Robot | None = None,
    estimator: ContactEstimator | None = None,
    progress: Callable[[float], None] | None = None,
) -> dict:
    robot = robot or load_robot()
    estimator = estimator or make_estimator("recommended", robot)
    world = World(robot, terrain=parse_terrain(cfg.terrain, cfg.seed), effects=cfg.effects)
    ctl = Controller(robot, estimator, gait=cfg.gait, mode=cfg.mode, swing=cfg.swing)
    hal = MockHAL(world)
    wall0 = time.perf_counter()

    world.reset(ctl.sit_joints(), body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
    hal.open()
    ctl.stand()
    while ctl.state is not RobotState.STANDING:
        _tick(ctl, hal)
    for _ in range(50):  # settle
        _tick(ctl, hal)

    vmax = ctl.max_speed()
    speed = vmax if cfg.speed is None else min(cfg.speed, vmax)
    v = ctl.walk(speed, 0.0, cfg.yaw_rate)
    start = world.trunk_position().copy()
    start_tick = ctl.tick
    max_time = cfg.max_time or (3.0 * cfg.distance / max(v.vx, 1e-3) + 10.0)
    trace = WalkTrace()
    fell = None
    walked = 0.0
    while True:
        _tick(ctl, hal)
        trace.contact.append(world.contacts().copy())
        tilt = world.trunk_tilt()
        trace.tilt.append(tilt)
        pos = world.trunk_position().copy()
        trace.position.append(pos)
        walked = float(np.hypot(*(pos - start)[:2]))
        t_walk = (ctl.tick - start_tick) * 0.01
        if tilt > FALL_TILT:
            fell = f"trunk tilted {math.degrees(tilt):.0f} deg at t={t_walk:.1f} s"
        elif world.trunk_on_ground():
            fell = f"trunk on the ground at t={t_walk:.1f} s"
        if fell or walked >= cfg.distance or t_walk >= max_time:
            break
        if progress and ctl.tick % 500 == 0:
            progress(min(walked / cfg.distance, 1.0))
    walk_ticks = ctl.tick - start_tick
    ctl.stop()
    if not fell:
        for _ in range(2000):
            if ctl.state is RobotState.STANDING:
                break
            _tick(ctl, hal)
            trace.contact.append(world.contacts().copy())
    wall = time.perf_counter() - wall0

    # Ground truth indexed by controller tick (tick numbers start at 1).
    during = np.zeros((ctl.tick + 1, 6), dtype=bool)
    during[start_tick + 1 : start_tick + 1 + len(trace.contact)] = np.array(trace.contact)
    observable = observable_contacts(during)
    records = [r for r in ctl.swings if r.start_tick > start_tick]
    outcomes = [classify_swing(r, observable) for r in records]
    tilt = np.array(trace.tilt)
    sim_time = world.time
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
