"""How fast the physics world runs: `bench_world()` -> a `scarab-bench-world/1` result dict.

The robot stands on the terrain and every joint follows a small sinusoid around the standing
pose (different frequency and phase per joint), so the servos, contacts and solver all work.
Each run builds a fresh world and times only the stepping; the real-time factor reported is the
median over the runs, and every run is listed with where MuJoCo's own timers put its time
(mj_step, of it collision and constraint solve) and the contacts and constraint rows per step.
"""
from __future__ import annotations

import math
import os
import platform
import statistics
import sys
import time

import mujoco
import numpy as np

from gait.robot import Robot, load_robot
from hal.emulator.terrain import Flat, Terrain
from hal.emulator.world import N_JOINTS, PHYSICS_TIMESTEP, World, standing_pose

SCHEMA = "scarab-bench-world/1"
CONTROL_PERIOD = 0.01  # s, the controller tick the world is stepped with
AMPLITUDE = 0.08  # rad of joint motion around the standing pose


def _goals(q0: np.ndarray, t: float) -> np.ndarray:
    k = np.arange(N_JOINTS)
    return q0 + AMPLITUDE * np.sin(2 * math.pi * (0.5 + 0.05 * k) * t + 0.7 * k)


def _run(robot: Robot, terrain: Terrain, seconds: float) -> dict:
    world = World(robot, terrain=terrain)
    q0 = standing_pose(robot)
    world.reset(q0, robot.gait.stand_height + robot.foot_radius + 0.002)
    steps = int(round(seconds / CONTROL_PERIOD))
    data = world.data
    for timer in data.timer:  # count the stepping only, not the model's first forward
        timer.duration, timer.number = 0.0, 0
    contacts = rows = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    for i in range(steps):
        world.set_goals(_goals(q0, i * CONTROL_PERIOD))
        world.step(CONTROL_PERIOD)
        contacts += data.ncon
        rows += data.nefc
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    sim = world.time
    # CPU time is reported too: on a shared machine it is less disturbed by other processes.
    return {"sim_seconds": sim, "wall_seconds": wall, "real_time_factor": sim / wall,
            "cpu_seconds": cpu, "cpu_real_time_factor": sim / cpu if cpu > 0 else None,
            "trunk_height_end": float(world.trunk_position()[2]),
            "mujoco": _mujoco_profile(data, wall, steps, contacts, rows)}


def _mujoco_profile(data, wall: float, ticks: int, contacts: int, rows: int) -> dict:
    """Wall time per physics step inside mj_step and two of its parts (MuJoCo's timers), the
    share of the run's wall time inside mj_step, and contacts and constraint rows per step."""
    timer = data.timer
    step = timer[mujoco.mjtTimer.mjTIMER_STEP]
    per_step = lambda t: 1e6 * t.duration / max(t.number, 1)  # noqa: E731
    return {"step_us": per_step(step),
            "collision_us": per_step(timer[mujoco.mjtTimer.mjTIMER_POS_COLLISION]),
            "constraint_us": per_step(timer[mujoco.mjtTimer.mjTIMER_CONSTRAINT]),
            "share_of_wall": step.duration / wall if wall > 0 else None,
            "contacts_per_step": contacts / max(ticks, 1), "rows_per_step": rows / max(ticks, 1)}


def bench_world(seconds: float = 20.0, terrain: Terrain = Flat(), runs: int = 3, robot: Robot | None = None) -> dict:
    """Time `runs` runs of `seconds` simulated seconds each; pure apart from the clock."""
    if seconds <= 0 or runs < 1:
        raise ValueError("bench_world: seconds must be > 0 and runs >= 1")
    robot = load_robot() if robot is None else robot
    results = [_run(robot, terrain, seconds) for _ in range(runs)]
    return {
        "schema": SCHEMA,
        "terrain": type(terrain).__name__.lower(),
        "sim_seconds": seconds,
        "wall_seconds": statistics.median(r["wall_seconds"] for r in results),
        "real_time_factor": statistics.median(r["real_time_factor"] for r in results),
        "cpu_real_time_factor": statistics.median(r["cpu_real_time_factor"] or 0.0 for r in results),
        "runs": results,
        "physics_timestep": PHYSICS_TIMESTEP,
        "servo_rate_hz": 1.0 / PHYSICS_TIMESTEP,
        "control_period": CONTROL_PERIOD,
        "joints": N_JOINTS,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "python": sys.version.split()[0],
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
        },
    }
