"""Dataset collection as a controller behaviour (seed sections 5.3, 5.9, 5.10, 5.11.1).

One leg follows a foot path in its leg frame, one sample per 100 Hz tick, open loop; the other
legs hold their pose. The behaviour is pure (no I/O, no clock): `step(measured)` returns the 18
goals of the next tick, like the `Controller`, so the same object drives the robot on its block
and the simulated world, and a dataset from either comes from identical commands. The paths:
random targets (`random_target_path`), the contact trials' circle (`circle_path`) and the
deployment triangle (`triangle_path`).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from gait.kinematics import LegKinematics, robot_kinematics
from gait.robot import LEG_NAMES, Robot, leg_joints
from gait.trajectory import interpolate_by_density, interpolate_by_step, sample_with_corner_ramps

DT = 0.01  # s, one sample per control tick
DENSITY_RANGE = (1, 10)  # points per cm of the random-density interpolation (seed 1-10 ppcm)
APPROACH_STEP = 0.002  # m per tick when moving to the start of a trial path


@dataclass(frozen=True)
class OperationalSpace:
    """The box random targets are drawn from, in the leg frame: radial reach (m), coxa sweep
    (rad), foot height (m). Around the walking workspace (stand reach 15 cm, stand height 9 cm,
    4 cm search depth, 7.5 cm triangle apex), so the data covers what a walking leg does."""

    reach: tuple[float, float] = (0.10, 0.19)
    sweep: tuple[float, float] = (-0.5, 0.5)
    height: tuple[float, float] = (-0.15, -0.01)

    def sample(self, kin: LegKinematics, rng: np.random.Generator) -> np.ndarray:
        while True:
            rho, sweep = rng.uniform(*self.reach), rng.uniform(*self.sweep)
            p = np.array([rho * math.cos(sweep), rho * math.sin(sweep), rng.uniform(*self.height)])
            if kin.reachable(p):
                return p


@dataclass(frozen=True)
class Rests:
    """A rest of `ticks` (uniform, inclusive) at a target with `probability`."""

    probability: float = 0.25
    ticks: tuple[int, int] = (10, 50)

    def __post_init__(self):
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"rest probability must be in [0, 1], got {self.probability}")
        if not 0 <= self.ticks[0] <= self.ticks[1]:
            raise ValueError(f"rest ticks must be 0 <= min <= max, got {self.ticks}")

    def draw(self, rng: np.random.Generator) -> int:
        # Both draws always happen, so the stream of random numbers does not depend on p.
        rest, ticks = rng.random() < self.probability, int(rng.integers(self.ticks[0], self.ticks[1] + 1))
        return ticks if rest else 0


NO_RESTS = Rests(0.0, (0, 0))


@dataclass(frozen=True)
class Interpolation:
    """How a segment between two targets is sampled: `step` m, or `density` points per cm, or a
    random density in [1, 10] points per cm per segment."""

    kind: str  # "step" | "density" | "random"
    value: float = 0.0

    @classmethod
    def parse(cls, text: str) -> "Interpolation":
        t = text.strip().lower()
        if t == "random":
            return cls("random")
        m = re.fullmatch(r"([0-9.]+)\s*(mm|cm|m)", t)
        if m:
            scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}[m.group(2)]
            value = float(m.group(1)) * scale
            if not 1e-5 <= value <= 0.05:
                raise ValueError(f"interpolation step {text!r} must be between 0.01 mm and 5 cm")
            return cls("step", value)
        m = re.fullmatch(r"([0-9.]+)\s*(?:/\s*cm|ppcm)", t)
        if m:
            value = float(m.group(1))
            if not 0.1 <= value <= 100:
                raise ValueError(f"interpolation density {text!r} must be 0.1 to 100 points per cm")
            return cls("density", value)
        raise ValueError(
            f"interpolation {text!r} not understood: use a step like 0.4mm, a density like 3/cm, or random"
        )

    def describe(self) -> str:
        if self.kind == "step":
            return f"{self.value * 1000:g}mm"
        if self.kind == "density":
            return f"{self.value:g}/cm"
        return f"random {DENSITY_RANGE[0]}-{DENSITY_RANGE[1]}/cm"

    def sample(self, a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Samples from a (excluded) to b (included)."""
        seg = np.stack([a, b])
        if self.kind == "step":
            pts = interpolate_by_step(seg, self.value)
        elif self.kind == "density":
            pts = interpolate_by_density(seg, self.value)
        else:
            pts = interpolate_by_density(seg, float(rng.integers(DENSITY_RANGE[0], DENSITY_RANGE[1] + 1)))
        return pts[1:]


# --- paths (leg frame, one row per tick) -------------------------------------------------------


def random_targets(kin: LegKinematics, n: int, rng: np.random.Generator,
                   space: OperationalSpace = OperationalSpace()) -> np.ndarray:
    """n reachable foot targets in the leg frame, uniform in the operational-space box."""
    return np.array([space.sample(kin, rng) for _ in range(n)])


def random_target_path(kin: LegKinematics, start: np.ndarray, n_targets: int, interp: Interpolation,
                       rng: np.random.Generator, space: OperationalSpace = OperationalSpace(),
                       rests: Rests = Rests()) -> np.ndarray:
    """Per-tick foot positions from `start` through `n_targets` random targets, resting at some.

    Segments are interpolated in Cartesian space by a fixed step (the seed's 0.4 mm), n points
    per cm, or a random 1-10 points per cm per segment (section 5.11.1). The rests matter:
    without samples of a leg at rest, a regressor never learns that a still goal means a still
    leg, and the ReLU net keeps the static offset the seed reports (section 5.11.3)."""
    if n_targets < 1:
        raise ValueError(f"need at least one target, got {n_targets}")
    pieces = [np.repeat(np.asarray(start, dtype=float)[None], rests.ticks[1], axis=0)]  # settle first
    prev = np.asarray(start, dtype=float)
    for _ in range(n_targets):
        target = space.sample(kin, rng)
        pieces.append(interp.sample(prev, target, rng))
        pieces.append(np.repeat(target[None], rests.draw(rng), axis=0))
        prev = target
    return np.concatenate(pieces)


def circle_path(center, diameter: float = 0.10, ticks: int = 100) -> np.ndarray:
    """`ticks` samples of a full circle in the leg frame's y-z plane, from the top, descending
    on the +y side first and ascending on the -y side; the last sample closes the circle. The
    contact trials run a 10 cm circle in 1 s (seed section 5.9): across the leg, all three
    joints move."""
    phi = 2.0 * math.pi * np.arange(1, ticks + 1) / ticks
    r = diameter / 2.0
    c = np.asarray(center, dtype=float)
    return np.column_stack([np.full(ticks, c[0]), c[1] + r * np.sin(phi), c[2] + r * np.cos(phi)])


def circle_start(center, diameter: float = 0.10) -> np.ndarray:
    c = np.asarray(center, dtype=float)
    return c + np.array([0.0, 0.0, diameter / 2.0])


def triangle_waypoints(bottom_mid, direction, circumradius: float = 0.05) -> np.ndarray:
    """The deployment triangle: bottom edge (the stance) centred on `bottom_mid` along the unit
    horizontal `direction` of walking, apex 1.5 circumradii up. A closed loop from the apex:
    down to the front (the end of a swing), back to the rear (stance), up to the apex. Starting
    at the top keeps the foot clear of an obstacle placed above the stance edge."""
    d = np.array([direction[0], direction[1], 0.0], dtype=float)
    d /= np.linalg.norm(d)
    half = circumradius * math.sqrt(3.0) / 2.0
    m = np.asarray(bottom_mid, dtype=float)
    front, rear = m + half * d, m - half * d
    apex = m + np.array([0.0, 0.0, 1.5 * circumradius])
    return np.array([apex, front, rear, apex])


def triangle_path(bottom_mid, direction, cycles: int, step: float, ramp: float,
                  circumradius: float = 0.05) -> np.ndarray:
    """`cycles` loops of the deployment triangle (seed section 5.10: circumradius 5 cm, in the
    vertical plane of walking) sampled at the controller's swing `step` with its corner ramps."""
    loop = sample_with_corner_ramps(triangle_waypoints(bottom_mid, direction, circumradius), step, ramp)
    return np.concatenate([loop] * cycles)


def approach_path(start, end, step: float = APPROACH_STEP, settle: int = 0) -> np.ndarray:
    """A straight move from `start` to `end` at `step` per tick, then `settle` ticks at `end`."""
    move = interpolate_by_step(np.stack([np.asarray(start, float), np.asarray(end, float)]), step)[1:]
    return np.concatenate([move, np.repeat(np.asarray(end, float)[None], settle, axis=0)])


# --- the behaviour ---------------------------------------------------------------------------------


class FootPathBehaviour:
    """Open-loop joint goals for all 18 joints: leg `leg` follows `path` (leg frame, one row per
    tick, through `ik_nearest`), the other legs hold `hold_joints`. Ticks before `record_from`
    bring the leg to the start of the part worth recording (a trial's first point)."""

    def __init__(self, robot: Robot, leg: str, path: np.ndarray, hold_joints: np.ndarray,
                 record_from: int = 0):
        if leg not in LEG_NAMES:
            raise ValueError(f"unknown leg {leg!r}; legs are {', '.join(LEG_NAMES)}")
        path = np.asarray(path, dtype=float)
        if path.ndim != 2 or path.shape[1] != 3 or len(path) == 0:
            raise ValueError(f"a foot path is (N, 3) positions, got shape {path.shape}")
        self.leg_name = leg
        self.leg = LEG_NAMES.index(leg)
        self.kin = robot_kinematics(robot)[self.leg]
        self.hold = np.asarray(hold_joints, dtype=float).copy()
        if self.hold.shape != (3 * len(LEG_NAMES),):
            raise ValueError(f"hold_joints must be ({3 * len(LEG_NAMES)},), got {self.hold.shape}")
        if not 0 <= record_from < len(path):
            raise ValueError(f"record_from {record_from} outside the path of {len(path)} ticks")
        self.path = path
        self.leg_goals = np.array([self.kin.ik_nearest(p) for p in path])
        self.record_from = record_from
        self.tick = 0

    def __len__(self) -> int:
        return len(self.leg_goals)

    @property
    def done(self) -> bool:
        return self.tick >= len(self.leg_goals)

    def initial_joints(self) -> np.ndarray:
        """The 18 joint angles to start from: the hold pose with the leg at the path's start."""
        return self.goals(0)

    def goals(self, k: int) -> np.ndarray:
        q = self.hold.copy()
        q[leg_joints(self.leg)] = self.leg_goals[min(k, len(self.leg_goals) - 1)]
        return q

    def step(self, measured: np.ndarray | None = None) -> np.ndarray:
        """The goals of this tick (open loop: `measured` is not used), then advance."""
        q = self.goals(self.tick)
        self.tick += 1
        return q


def random_targets_behaviour(robot: Robot, leg: str, n_targets: int, interp: Interpolation,
                             hold_joints: np.ndarray, seed: int = 0, *,
                             space: OperationalSpace = OperationalSpace(),
                             rests: Rests = Rests()) -> FootPathBehaviour:
    """The seed's dataset behaviour: random targets from the leg's hold pose, deterministic in
    `seed`."""
    i = LEG_NAMES.index(leg) if leg in LEG_NAMES else -1
    if i < 0:
        raise ValueError(f"unknown leg {leg!r}; legs are {', '.join(LEG_NAMES)}")
    kin = robot_kinematics(robot)[i]
    start = kin.fk(np.asarray(hold_joints, dtype=float)[leg_joints(i)])
    path = random_target_path(kin, start, n_targets, interp, np.random.default_rng(seed), space, rests)
    return FootPathBehaviour(robot, leg, path, hold_joints)


def trial_behaviour(robot: Robot, leg: str, start, trial: np.ndarray, hold_joints: np.ndarray, *,
                    lead: int = 10, tail: int = 10, settle: int = 50,
                    from_hold: bool = True) -> FootPathBehaviour:
    """A trial path (circle, triangle loops) whose samples follow `start`: move from the hold
    pose to `start` (`from_hold`; otherwise the leg is taken to start there, as a world reset
    puts it, and no path through an obstacle is needed), settle, then record `lead` ticks at
    rest, the trial, and `tail` ticks at rest at its end."""
    i = LEG_NAMES.index(leg)
    kin = robot_kinematics(robot)[i]
    trial = np.asarray(trial, dtype=float)
    first = np.asarray(start, dtype=float)
    here = kin.fk(np.asarray(hold_joints, dtype=float)[leg_joints(i)]) if from_hold else first
    approach = approach_path(here, first, settle=settle)
    path = np.concatenate([approach, np.repeat(first[None], lead, axis=0), trial,
                           np.repeat(trial[-1:], tail, axis=0)])
    return FootPathBehaviour(robot, leg, path, hold_joints, record_from=len(approach))
