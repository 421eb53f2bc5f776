"""The seed thesis's datasets, generated in the physics world on the block (seed 5.3, 5.9-5.11).

A `DatasetSpec` says what to collect (behaviour, leg, effects, obstacles). `collect` runs the
`gait.collection` behaviour against `World(block=True)` in lockstep at 100 Hz and returns a
scarab-log v1 `JointLog` with ground-truth contact: row k holds the goal sent in tick k and the
position read at the start of tick k, and `contact[k]` says whether the leg touched anything
during tick k-1. Everything is deterministic from the spec, so `DatasetCache` regenerates a
dataset on demand, named by a hash of the spec, the robot and `GENERATOR_VERSION`; datasets
are never committed. `TABLE3` holds the effect magnitudes for the seed's Table 3.

Row alignment and why each Table 3 magnitude: docs/design/datasets.md.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from lab.logio import JointLog, LogFormatError, LogWriter, read_log
from gait.collection import (
    FootPathBehaviour, Interpolation, NO_RESTS, Rests, circle_path, circle_start,
    random_targets_behaviour, trial_behaviour, triangle_path, triangle_waypoints,
)
from gait.kinematics import LegKinematics, robot_kinematics
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot, load_robot
from hal.emulator.effects import Effect, format_effect, parse_effect
from hal.emulator.world_variant import WorldVariant
from hal.emulator.terrain import MjcfFragment
from hal.emulator.world import BLOCK_HEIGHT, LINK_RADIUS, World, standing_pose

# bump when collection or the world changes what a spec produces; 2 (2026-12-21): a band about
# -1 rad on a joint with gear play pulls towards -1 rad, not 0 (hal/emulator/world.py)
GENERATOR_VERSION = 2
PERIOD = 0.01

# Contact trials (seed 5.9): 10 cm circle in 1 s, centre in the LF leg frame.
CIRCLE_CENTER = (0.15, 0.0, -0.10)
CIRCLE_DIAMETER = 0.10
CIRCLE_TICKS = 100
SLAB = 0.02  # m, thickness of obstacle slabs
FEMUR_OBSTACLE_ONSET = {"T5": 75, "T6": 92}  # circle tick of femur contact: mid-ascent, near the end


# --- obstacles as world geometry ------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """A fixed box: centre (world, m), half extents (m) and yaw (rad) about z."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class BlockFixture:
    """A terrain for the block: the floor far below plus boxes anywhere (above a link, too),
    so obstacles can meet a leg that hangs in the air. Emits MJCF like `hal.emulator.terrain`."""

    boxes: tuple[Box, ...] = ()

    def mjcf(self) -> MjcfFragment:
        geoms = ['<geom name="floor" type="plane" size="50 50 0.1" class="terrain"/>']
        for i, b in enumerate(self.boxes):
            geoms.append(
                f'<geom name="obstacle{i}" type="box" pos="{_v(b.center)}" size="{_v(b.half)}" '
                f'euler="0 0 {b.yaw:.9g}" class="terrain"/>'
            )
        return MjcfFragment("", "\n".join(geoms))

    def height_at(self, x: float, y: float) -> float:
        h = 0.0
        for b in self.boxes:
            c, s = math.cos(-b.yaw), math.sin(-b.yaw)
            dx, dy = x - b.center[0], y - b.center[1]
            if abs(c * dx - s * dy) <= b.half[0] and abs(s * dx + c * dy) <= b.half[1]:
                h = max(h, b.center[2] + b.half[2])
        return h


def _v(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _leg_box(kin: LegKinematics, lo, hi) -> Box:
    """A box spanning [lo, hi] in the leg frame, as a world box on the block."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre = kin.leg_to_body((lo + hi) / 2) + np.array([0.0, 0.0, BLOCK_HEIGHT])
    return Box(tuple(centre), tuple((hi - lo) / 2), kin.yaw)


def foot_obstacle(kin: LegKinematics, path: np.ndarray, above_lowest: float, foot_radius: float) -> Box:
    """A slab under the whole path whose top the foot (sphere centre) meets `above_lowest` m
    above the path's lowest point."""
    top = float(path[:, 2].min()) + above_lowest - foot_radius
    margin = np.array([0.06, 0.03, 0.0])  # wide radially: a pressed foot slides outward
    lo, hi = path.min(axis=0) - margin, path.max(axis=0) + margin
    return _leg_box(kin, (lo[0], lo[1], top - SLAB), (hi[0], hi[1], top))


def _femur_points(kin: LegKinematics, q, s: np.ndarray) -> np.ndarray:
    """(len(s), 3) points on the femur axis at distances s from the femur joint (leg frame)."""
    c, f = float(q[0]), float(q[1])
    rho = kin.a_c + s * math.cos(f)
    return np.column_stack([rho * math.cos(c), rho * math.sin(c), s * math.sin(f)])


def femur_obstacle(kin: LegKinematics, path: np.ndarray, onset: int, until: int) -> Box:
    """A slab above the femur, met by the femur's top at path sample `onset` while it rises
    (the ascent of the circle, on the -y side), spanning the femur's sweep to sample `until`.
    Its edge stays clear of where the femur starts (y = 0), so only the ascent meets it."""
    radius = LINK_RADIUS[1]
    s = np.linspace(0.3, 1.0, 8) * kin.a_f
    q_on = kin.ik_nearest(path[onset])
    pts = np.concatenate([_femur_points(kin, kin.ik_nearest(path[k]), s) for k in range(onset, until + 1)])
    bottom = float(_femur_points(kin, q_on, s)[:, 2].max()) + radius - 0.001  # 1 mm into the femur
    y_hi = -(radius + 0.004)  # clear of the femur at the trial start
    lo = (pts[:, 0].min() - 0.01, min(pts[:, 1].min(), y_hi - 0.01) - radius, bottom)
    hi = (pts[:, 0].max() + 0.01, y_hi, bottom + SLAB)
    return _leg_box(kin, lo, hi)


# --- what to collect ------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset. `behaviour`: random | circle | triangle. For `random`: targets, interp, rest
    probability. `obstacle`: "" (none), "foot:H" (slab met H m above the path's lowest point) or
    "femur:T5"/"femur:T6" (slab above the femur). For `triangle`: cycles per trial."""

    name: str
    behaviour: str = "random"
    leg: str = "LF"
    targets: int = 100
    interp: str = "0.4mm"
    rest_probability: float = Rests().probability
    effects: tuple[str, ...] = ()
    obstacle: str = ""
    cycles: int = 1
    seed: int = 0
    description: str = ""
    variant: WorldVariant | None = None  # the world's structures beyond the robot (a test reality)

    def __post_init__(self):
        if self.behaviour not in ("random", "circle", "triangle"):
            raise ValueError(f"dataset {self.name}: behaviour must be random, circle or triangle")
        if self.leg not in LEG_NAMES:
            raise ValueError(f"dataset {self.name}: unknown leg {self.leg!r}; legs are {', '.join(LEG_NAMES)}")
        if self.targets < 1 or self.cycles < 1:
            raise ValueError(f"dataset {self.name}: targets and cycles must be >= 1")
        Interpolation.parse(self.interp)
        for e in self.effects:
            parse_effect(e)
        Rests(self.rest_probability)
        if self.obstacle and not re.fullmatch(r"foot:[0-9.]+|femur:T[56]", self.obstacle):
            raise ValueError(f"dataset {self.name}: obstacle {self.obstacle!r} is not foot:H or femur:T5|T6")

    def key(self, robot: Robot) -> str:
        """Content hash: the spec (minus its description), the robot, the generator version."""
        d = asdict(self)
        d.pop("description")
        if d["variant"] is None:
            d.pop("variant")  # keys of plain-world specs stay as they were
        blob = json.dumps({"spec": d, "robot": repr(robot), "version": GENERATOR_VERSION}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    def file_name(self, robot: Robot) -> str:
        slug = re.sub(r"[^A-Za-z0-9]+", "_", self.name).strip("_") or "dataset"
        return f"{slug}-{self.key(robot)[:12]}.csv"


def parse_effects(texts: Iterable[str], robot: Robot | None = None) -> tuple[Effect, ...]:
    return tuple(parse_effect(t, robot) for t in texts)


def _circle_trial(kin: LegKinematics) -> tuple[np.ndarray, np.ndarray]:
    return circle_start(CIRCLE_CENTER, CIRCLE_DIAMETER), circle_path(CIRCLE_CENTER, CIRCLE_DIAMETER, CIRCLE_TICKS)


def _triangle_trial(robot: Robot, kin: LegKinematics, cycles: int) -> tuple[np.ndarray, np.ndarray]:
    g = robot.gait
    walk = kin.body_to_leg(kin.mount + np.array([1.0, 0.0, 0.0]))  # body +x in the leg frame
    direction = walk / np.linalg.norm(walk[:2])
    mid = np.array([g.stand_reach, 0.0, -g.stand_height])
    path = triangle_path(mid, direction, cycles, g.swing_step, g.swing_ramp, g.triangle_circumradius)
    return triangle_waypoints(mid, direction, g.triangle_circumradius)[0], path


def build(spec: DatasetSpec, robot: Robot) -> tuple[FootPathBehaviour, BlockFixture]:
    """The behaviour and the obstacles of a spec (pure)."""
    hold = standing_pose(robot)
    kin = robot_kinematics(robot)[LEG_NAMES.index(spec.leg)]
    if spec.behaviour == "random":
        rests = Rests(spec.rest_probability) if spec.rest_probability > 0 else NO_RESTS
        beh = random_targets_behaviour(robot, spec.leg, spec.targets, Interpolation.parse(spec.interp),
                                       hold, spec.seed, rests=rests)
        trial = beh.path
    else:
        start, trial = _circle_trial(kin) if spec.behaviour == "circle" else _triangle_trial(robot, kin, spec.cycles)
        beh = trial_behaviour(robot, spec.leg, start, trial, hold, from_hold=False)
    boxes = []
    if spec.obstacle.startswith("foot:"):
        boxes.append(foot_obstacle(kin, trial, float(spec.obstacle[5:]), robot.foot_radius))
    elif spec.obstacle.startswith("femur:"):
        onset = FEMUR_OBSTACLE_ONSET[spec.obstacle[6:]]
        boxes.append(femur_obstacle(kin, trial, onset - 1, min(onset + 20, len(trial) - 3)))
    return beh, BlockFixture(tuple(boxes))


def record_on_block(world: World, beh, progress: Callable[[float], None] | None = None) -> tuple:
    """Run behaviour `beh` in `world` (on the block) from its initial joints -> (set, meas,
    contact) of its leg from row `beh.record_from` on: row k holds the goal sent in tick k, the
    position read at its start, and whether the leg touched anything in tick k-1."""
    world.reset(beh.initial_joints(), BLOCK_HEIGHT)
    leg, n = beh.leg, len(beh)
    cols = slice(3 * leg, 3 * leg + 3)
    rows = n - beh.record_from
    set_q, meas_q = np.empty((rows, 3)), np.empty((rows, 3))
    contact = np.zeros(rows, dtype=bool)
    touched = False
    for k in range(n):
        measured = world.measured()
        goals = beh.step(measured)
        i = k - beh.record_from
        if i >= 0:
            set_q[i], meas_q[i], contact[i] = goals[cols], measured[cols], touched
        world.set_goals(goals)
        world.step(PERIOD)
        touched = bool(world.contacts()[leg])
        if progress and k % 2000 == 0:
            progress(k / n)
    return set_q, meas_q, contact


def collect(spec: DatasetSpec, robot: Robot | None = None,
            progress: Callable[[float], None] | None = None) -> JointLog:
    """Run the spec's behaviour in the world on the block; the recorded rows as a JointLog."""
    robot = robot or load_robot()
    beh, fixture = build(spec, robot)
    world = World(robot, terrain=fixture, block=True, effects=parse_effects(spec.effects, robot), variant=spec.variant)
    set_q, meas_q, contact = record_on_block(world, beh, progress)
    rows = len(set_q)
    meta = {"period": repr(PERIOD), "source": f"scarab collect: {spec.behaviour} behaviour in the world on the block",
            "dataset": spec.name, "leg": spec.leg, "seed": str(spec.seed), "generator": str(GENERATOR_VERSION)}
    if spec.behaviour == "random":
        meta.update(targets=str(spec.targets), interpolation=spec.interp.replace(" ", ""),
                    rests=str(spec.rest_probability))
    if spec.effects:
        meta["effects"] = ";".join(format_effect(e) for e in parse_effects(spec.effects, robot))
    if spec.obstacle:
        meta["obstacle"] = spec.obstacle
    if spec.variant is not None and not spec.variant.is_default:
        meta["world_variant"] = json.dumps(spec.variant.as_dict(), separators=(",", ":"))
    return JointLog(meta, np.arange(rows) * PERIOD, np.full(rows, spec.leg, dtype="<U2"), JOINT_NAMES,
                    set_q, meas_q, contact)


def write_dataset(path: str | Path, log: JointLog) -> None:
    with LogWriter(path, log.joints, log.meta, with_leg=log.leg is not None,
                   with_contact=log.contact is not None) as w:
        w.write_log(log)


# --- the seed's catalogue ------------------------------------------------------------------------


@dataclass(frozen=True)
class SeedDataset:
    name: str
    effects: tuple[str, ...]
    seed_targets: int
    seed_size: int
    seed_description: str


TABLE3 = (
    SeedDataset("vanilla", (), 2000, 55333, "No modifications"),
    SeedDataset("halved(t)", ("payload:tibia:-0.012,0.099",), 1000, 27859, "Weight of tibia link reduced by 12 g"),
    SeedDataset("weight(t)", ("payload:tibia:+0.031",), 1000, 27033, "Weight of tibia link increased by 31 g"),
    SeedDataset("weight(f)", ("payload:femur:+0.031",), 1000, 27603, "Weight of femur link increased by 31 g"),
    SeedDataset("loosen(t)", ("backlash:tibia:0.15",), 1000, 26994, "Tibia link freely moving regardless of tibia servo position"),
    SeedDataset("rubber(t)", ("spring:tibia:0.2,-1.0",), 1000, 27277, "Tibia joint load increased with rubber band"),
    SeedDataset("rubber(f)", ("spring:femur:0.2,-1.0",), 1000, 27273, "Femur joint load increased with rubber band"),
    SeedDataset("rubber(f,t)", ("spring:femur:0.2,-1.0", "spring:tibia:0.2,-1.0"), 1000, 27493,
                "Merge of rubber(t) and rubber(f) setups"),
)
# Our targets lie ~9 cm apart (the seed's sizes imply ~1.1 cm): at 0.4 mm per tick with the
# default rests a target costs ~202 samples, so Table 3 is reproduced at the seed's *sizes* with
# ~7x fewer targets (the seed's 2000/1000 targets would take ~15 min of simulation per 1000).
SAMPLES_PER_TARGET = 202
DENSITY_REST_PROBABILITY = 0.1  # at 1 point per cm a segment is ~9 samples: rests would dominate

TRIALS = (
    ("T1", "", "Collision free path."),
    ("T2", "foot:0.075", "Foot-tip collides 7.5 cm from the lowest trajectory point."),
    ("T3", "foot:0.045", "Foot-tip collides 4.5 cm from the lowest trajectory point."),
    ("T4", "foot:0.015", "Foot-tip collides 1.5 cm from the lowest trajectory point."),
    ("T5", "femur:T5", "Femur link collides in the middle of the ascending."),
    ("T6", "femur:T6", "Femur link near the end of the leg movement."),
)
DEPLOY_OBSTACLES = (0.01, 0.02, 0.03, 0.04)  # m above the stance edge: ground higher than expected


def size_matched_targets(d: SeedDataset, fraction: float = 1.0) -> int:
    """Targets giving `fraction` of the seed's dataset size."""
    return max(3, round(d.seed_size * fraction / SAMPLES_PER_TARGET))


def table3_specs(fraction: float = 1.0) -> list[DatasetSpec]:
    """The eight Table 3 datasets at `fraction` of the seed's sizes; each with its own target
    seed, as the seed collected each dataset separately."""
    return [DatasetSpec(d.name, targets=size_matched_targets(d, fraction), effects=d.effects, seed=100 + i,
                        description=f"{d.seed_description} ({' '.join(d.effects) or 'no effect'})")
            for i, d in enumerate(TABLE3)]


def density_specs(targets: int) -> list[DatasetSpec]:
    """Section 5.11.1: 1..10 points per cm and a random 1-10 per segment (the same targets)."""
    specs = [DatasetSpec(f"{n}ppcm", targets=targets, interp=f"{n}/cm", seed=200,
                         rest_probability=DENSITY_REST_PROBABILITY, description=f"{n} samples per cm")
             for n in range(1, 11)]
    specs.append(DatasetSpec("1-10ppcm", targets=targets, interp="random", seed=200,
                             rest_probability=DENSITY_REST_PROBABILITY,
                             description="a random 1-10 samples per cm per segment"))
    return specs


def contact_specs() -> list[DatasetSpec]:
    return [DatasetSpec(name, behaviour="circle", obstacle=obstacle, description=text)
            for name, obstacle, text in TRIALS]


def deployment_specs(cycles: int) -> list[DatasetSpec]:
    """The deployment triangle: free, then with the ground higher than the stance edge."""
    specs = [DatasetSpec("triangle", behaviour="triangle", cycles=cycles, description="deployment triangle, free")]
    specs += [DatasetSpec(f"triangle+{h * 100:g}cm", behaviour="triangle", cycles=cycles, obstacle=f"foot:{h:g}",
                          description=f"deployment triangle, ground {h * 100:g} cm above the stance edge")
              for h in DEPLOY_OBSTACLES]
    return specs


FULL_DENSITY_TARGETS = 200  # the seed used 1000 per density dataset
FULL_DEPLOY_CYCLES = 5


def catalogue() -> dict[str, DatasetSpec]:
    """Every named dataset at the sizes `scarab experiment --profile full` uses."""
    specs = table3_specs() + density_specs(FULL_DENSITY_TARGETS) + contact_specs() + deployment_specs(FULL_DEPLOY_CYCLES)
    return {s.name: s for s in specs}


# --- the cache ----------------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    env = os.environ.get("SCARAB_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "scarabd" / "datasets"


def _collect_to(spec: DatasetSpec, robot: Robot, path: str) -> str:
    write_dataset(path, collect(spec, robot))
    return path


@dataclass
class DatasetCache:
    """Datasets generated on demand into `root`, named by their content hash. With `world`
    (anything with `.robot` and `.variant`: a test reality), every dataset is made in that
    world instead of ours; `robot` stays the one the tools are told about."""

    root: Path = field(default_factory=default_cache_dir)
    robot: Robot = field(default_factory=load_robot)
    world: object | None = None

    def _in_world(self, spec: DatasetSpec) -> tuple[DatasetSpec, Robot]:
        if self.world is None:
            return spec, self.robot
        return replace(spec, variant=self.world.variant), self.world.robot

    def path(self, spec: DatasetSpec) -> Path:
        s, robot = self._in_world(spec)
        return Path(self.root) / s.file_name(robot)

    def ensure(self, specs: Iterable[DatasetSpec], jobs: int = 1,
               progress: Callable[[float], None] | None = None) -> None:
        """Generate the missing ones, `jobs` world processes at a time."""
        missing = [s for s in dict.fromkeys(specs) if not self.path(s).is_file()]
        if not missing:
            return
        Path(self.root).mkdir(parents=True, exist_ok=True)
        if jobs <= 1 or len(missing) == 1:
            for i, s in enumerate(missing):
                _collect_to(*self._in_world(s), str(self.path(s)))
                if progress:
                    progress((i + 1) / len(missing))
            return
        import multiprocessing

        # spawn: a clean interpreter per worker (MuJoCo and BLAS threads do not survive fork well)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_collect_to, *self._in_world(s), str(self.path(s))) for s in missing]
            for i, f in enumerate(futures):
                f.result()
                if progress:
                    progress((i + 1) / len(missing))

    def load(self, spec: DatasetSpec) -> JointLog:
        path = self.path(spec)
        if not path.is_file():
            self.ensure([spec])
        try:
            return read_log(path)
        except LogFormatError:
            path.unlink(missing_ok=True)  # a damaged cache entry: make it again
            self.ensure([spec])
            return read_log(path)
