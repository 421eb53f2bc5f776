"""Contact benchmark: a scored lockstep walk that keeps what `scarab walk` summarises away.

The walk of `lab.lockstep_walk` (stand, settle, walk along +x), scored swing by swing
against the world's ground truth: each swing's outcome, how far the commanded foot travelled past
its first contact, and the time spent in the estimator, which the benchmark needs for latency
distributions, late detections in millimetres and prediction time. Optionally with one-tick
reading spikes in what the estimator is fed (`Spikes`), and each swing numbered per leg across
walks (the swings after a change).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from lab.experiments.cb_metrics import Scored
from lab.lockstep_walk import walk_in_world
from lab.touchdowns import classify_swing
from hal.ax12 import RAD_PER_TICK
from gait.contact import ContactEstimator, Estimate
from gait.kinematics import robot_kinematics
from gait.robot import Robot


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
class Spikes:
    """One-tick reading spikes in the positions the estimator is fed (the potentiometer's noise, a
    bus glitch): each leg-tick of a swing, with probability `rate`, one joint picked at random reads
    a whole number of AX-12 ticks in [lo, hi] off, either way, for that tick only. The gait and the
    world see the true reading. Reproducible from `seed`."""

    rate: float
    lo: int
    hi: int
    seed: int = 0


class SpikedEstimator:
    """Feeds `inner` the reading with `Spikes` added; counts them (all, and during descents)."""

    def __init__(self, inner: ContactEstimator, spikes: Spikes):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.spikes = spikes
        self.rng = np.random.default_rng(spikes.seed)
        self.injected = 0
        self.during_descent = 0

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        self.inner.start_swing(leg, measured, goal)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        sp, rng = self.spikes, self.rng
        if rng.random() < sp.rate:
            measured = np.array(measured, dtype=float)
            measured[rng.integers(3)] += (1 if rng.random() < 0.5 else -1) * int(rng.integers(sp.lo, sp.hi + 1)) * RAD_PER_TICK
            self.injected += 1
            self.during_descent += bool(checking)
        return self.inner.update(leg, goal, measured, checking)


@dataclass(frozen=True)
class WalkResult:
    swings: list[Scored]  # push_m: commanded foot travel past first contact (detections)
    distance_m: float
    walk_seconds: float  # simulated
    fell: str | None
    update_calls: int
    update_seconds: float
    spikes: dict | None = None  # with Spikes: {"injected", "during_descent"}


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
                gait: str = "tripod", swing: str = "triangle", effects=(), progress=None, spikes: Spikes | None = None,
                counts: dict | None = None, world=None) -> WalkResult:
    """Walk `distance` m with `estimator` deciding every touchdown; every swing scored. spikes:
    one-tick reading spikes in what the estimator is fed; counts: swings so far per leg, carried
    from walk to walk (each Scored.index continues from it). `world`:
    a test reality (`.robot`, `.variant`) to walk in; the controller is still told `robot`."""
    timed = TimedEstimator(estimator)
    fed = timed if spikes is None else SpikedEstimator(timed, spikes)
    counts = {} if counts is None else counts
    # an estimator that stops legs early walks slowly; past twice the nominal time it has shown that
    run = walk_in_world(robot, fed, terrain=terrain, seed=seed, distance=distance, gait=gait, swing=swing,
                        effects=effects, max_time=lambda vx: 2.0 * distance / max(vx, 1e-3) + 5.0,
                        history=1_000_000, record_goals=True, progress=progress,
                        world_robot=None if world is None else world.robot,
                        variant=None if world is None else world.variant)
    observable = run.observable()
    goals = np.zeros((run.ctl.tick + 1, 18))
    goals[1:] = np.array(run.goals)  # tick numbers start at 1
    kin = robot_kinematics(robot)
    scored = []
    for rec in run.walking_swings():
        out = classify_swing(rec, observable)
        push = None
        if out.latency is not None:
            push = commanded_push(goals[:, 3 * rec.leg : 3 * rec.leg + 3], kin[rec.leg], out.ground_tick, rec.end_tick)
        counts[rec.leg] = counts.get(rec.leg, 0) + 1
        scored.append(Scored(out, push, counts[rec.leg], rec.end_tick > rec.touchdown_tick))
    return WalkResult(scored, run.walked, run.walk_ticks * 0.01, run.fall, timed.calls, timed.seconds,
                      None if spikes is None else {"injected": fed.injected, "during_descent": fed.during_descent})
