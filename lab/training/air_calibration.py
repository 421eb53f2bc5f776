"""Calibrating the free-run estimator's decision on swings in the air.

The swings of `gait.air_swings` run on a leg of the robot on its block (here: the world in block
mode); each becomes one segment of a scarab-log v1 log (the return moves are left out, so a time
gap separates the swings). The descent of each swing (after its highest point, as the gait
defines it) is where the gait checks for contact; the free-run residuals there set the
decision statistics.
"""
from __future__ import annotations

import numpy as np

from lab.logio import JointLog
from estimator.oe import FreeRunModel, RecordedSwing
from estimator.oe import descent_residuals as oe_descent_residuals
from estimator.oe_decision import Calibration, FootLever, calibrate
from gait.air_swings import plan_air_swings
from gait.kinematics import robot_kinematics
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot

DT = 0.01


def collect_air_swings(robot: Robot, leg: str, n_swings: int, *, seed: int = 0, effects=(),
                       world=None, progress=None) -> JointLog:
    """Run the air swings on the world in block mode; one log segment per swing.
    progress(fraction) is called after each swing."""
    from hal.emulator.world import World
    from gait.controller import Controller
    from estimator.threshold import ThresholdEstimator

    i = LEG_NAMES.index(leg)
    world = world or World(robot, block=True, effects=effects)
    hold = Controller(robot, ThresholdEstimator()).stand_feet()
    kin = robot_kinematics(robot)
    goals = np.concatenate([kin[k].ik_nearest_body(hold[k]) for k in range(6)])
    world.reset(goals, body_height=0.30)
    for _ in range(30):
        world.set_goals(goals)
        world.step(DT)
    t, sets, meas = [], [], []
    tick = 0
    for n, (move, swing) in enumerate(plan_air_swings(robot, leg, n_swings, seed), start=1):
        for p in move:  # unrecorded: brings the foot to the swing's start and rests
            goals[3 * i : 3 * i + 3] = kin[i].ik_nearest(p)
            world.set_goals(goals)
            world.step(DT)
            tick += 1
        for p in swing.path:
            q = world.measured()[3 * i : 3 * i + 3]
            goals[3 * i : 3 * i + 3] = kin[i].ik_nearest(p)
            t.append(tick * DT)
            sets.append(goals[3 * i : 3 * i + 3].copy())
            meas.append(q)
            world.set_goals(goals)
            world.step(DT)
            tick += 1
        if progress is not None:
            progress(n / n_swings)
    meta = {"period": f"{DT:g}", "source": f"air swings, {leg} on the block", "leg": leg,
            "swings": str(n_swings), "seed": str(seed)}
    return JointLog(meta, np.array(t), None, JOINT_NAMES, np.array(sets), np.array(meas), None)


def swing_descents(log: JointLog, robot: Robot, leg: str) -> list[tuple[int, int, int]]:
    """(start, first descending row, end) of each swing segment of an air-swing log."""
    kin = robot_kinematics(robot)[LEG_NAMES.index(leg)]
    out = []
    for a, b in log.segment_bounds():
        z = np.array([kin.fk(q)[2] for q in log.set[a:b]])
        apex = int(np.flatnonzero(z >= z.max() - 1e-9)[-1])
        if apex + 1 < b - a:
            out.append((a, a + apex + 1, b))
    return out


def descent_residuals(model: FreeRunModel, log: JointLog, robot: Robot, leg: str,
                      lever: FootLever | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Residuals (expected - measured) and touchdown directions (`FootLever.directions` of the
    model's positions) over the descent of each swing, what `calibrate` takes; computed by the
    estimator itself (no adaptation, no decision) fed the log row by row as the gait feeds it:
    row k's goal is in force until row k + 1's measurement (`estimator.oe.descent_residuals`,
    which the daemon's calibration uses on the robot's own swings)."""
    swings = [RecordedSwing(log.set[a:b], log.meas[a:b], d - a) for a, d, b in swing_descents(log, robot, leg)]
    if not swings:
        raise ValueError("no swing descents in the log: not an air-swing log")
    return oe_descent_residuals(model, swings, lever or FootLever.from_robot(robot))


def calibrate_on_air_swings(model: FreeRunModel, log: JointLog, robot: Robot, leg: str) -> Calibration:
    res, dirs = descent_residuals(model, log, robot, leg)
    return calibrate(res, dirs, model.calibration.checked if model.calibration is not None else (False, True, True),
                     by_tick=True)
