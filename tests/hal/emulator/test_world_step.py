"""The world's step as docs/design/world-speed.md leaves it: which geoms collide with what, the
batched step against the per-tick servo reference, determinism."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from gait.robot import LEG_NAMES, load_robot
from hal.emulator.effects import parse_effect
from hal.emulator.terrain import Flat, Obstacle, Rough, Steps
from hal.emulator.world import World, standing_pose

ROBOT = load_robot()
STAND_Q = standing_pose(ROBOT)
TERRAINS = {
    "flat": (Flat(), (0.0, 0.0)),
    "steps": (Steps(0.04, count=3), (0.5, 0.0)),  # on the first tread
    "rough": (Rough(seed=2), (1.2, 0.1)),  # among the bumps, off the clear disc
    "obstacle": (Obstacle(0.0, 0.0, 0.8, 0.7, 0.05), (0.0, 0.0)),  # on the box
}


def _robot_geoms(world: World) -> list[int]:
    m = world.model
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]


def _contact_pairs(world: World) -> set[tuple[int, int]]:
    d = world.data
    return {(int(c.geom1), int(c.geom2)) for c in d.contact[: d.ncon]}


def _goals(t: float) -> np.ndarray:
    k = np.arange(len(STAND_Q))
    return STAND_Q + 0.08 * np.sin(2 * math.pi * (0.5 + 0.05 * k) * t + 0.7 * k)


# --- what collides with what (the model: every robot geom with the terrain, nothing else) ----


@pytest.mark.parametrize("kind", list(TERRAINS))
def test_every_robot_geom_collides_with_every_terrain_kind(kind):
    terrain, (x, y) = TERRAINS[kind]
    world = World(ROBOT, terrain=terrain)
    m, d = world.model, world.data
    for g in _robot_geoms(world):
        # Move the robot so that this geom's centre sits on the ground: it must touch it.
        world.reset(STAND_Q, 0.5, body_xy=(x, y))
        gx, gy, gz = d.geom_xpos[g]
        world.reset(STAND_Q, 0.5 + terrain.height_at(x, y) - gz, body_xy=(2 * x - gx, 2 * y - gy))
        assert np.allclose(d.geom_xpos[g][:2], (x, y), atol=1e-9)
        touching = {pair for pair in _contact_pairs(world) if g in pair}
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        assert touching, f"{name} does not collide with {kind} terrain"
        assert all(m.geom_bodyid[a] == 0 or m.geom_bodyid[b] == 0 for a, b in touching), name


def test_legs_collide_with_neither_each_other_nor_the_trunk():
    world = World(ROBOT, block=True)  # no ground within reach: any contact is robot on robot
    rng = np.random.default_rng(4)
    lower, upper = world.joint_map.lower, world.joint_map.upper
    overlapping = 0
    for _ in range(200):
        q = rng.uniform(lower, upper)
        world.reset(q, 3.0)
        assert world.data.ncon == 0
        overlapping += _links_overlap(world)
    assert overlapping > 20  # the poses did put links of different legs or the trunk inside each other


def _links_overlap(world: World) -> bool:
    """Some pair of robot geoms of different bodies (not parent and child) overlap, judged by
    MuJoCo's own distance with every collision filter off."""
    m, d = world.model, world.data
    geoms = _robot_geoms(world)
    for i, a in enumerate(geoms):
        for b in geoms[i + 1:]:
            ba, bb = m.geom_bodyid[a], m.geom_bodyid[b]
            if ba == bb or m.body_parentid[ba] == bb or m.body_parentid[bb] == ba:
                continue
            if mujoco.mj_geomDistance(m, d, a, b, 0.0, None) < 0.0:
                return True
    return False


def test_a_falling_trunk_lands_on_rough_ground():
    world = World(ROBOT, terrain=Rough(seed=1))
    world.reset(STAND_Q, ROBOT.gait.stand_height + ROBOT.foot_radius + 0.01)
    world.step(0.3)
    world.set_torque(False)
    landed = False
    for _ in range(300):
        world.step()
        landed |= world.trunk_on_ground()
    assert landed and world.trunk_position()[2] < 0.06


def test_every_foot_stands_on_every_terrain_kind():
    for kind, (terrain, (x, y)) in TERRAINS.items():
        world = World(ROBOT, terrain=terrain)
        ground = max(terrain.height_at(x + dx, y + dy) for dx in (-0.2, 0.0, 0.2) for dy in (-0.2, 0.0, 0.2))
        world.reset(STAND_Q, ground + ROBOT.gait.stand_height + ROBOT.foot_radius + 0.005, body_xy=(x, y))
        world.step(0.5)
        feet = set(world._feet.tolist())
        on_ground = {g for pair in _contact_pairs(world) for g in pair if g in feet}
        assert len(on_ground) >= 3, kind  # a stance: the robot stands on its feet, whatever the ground
        assert world.contacts().sum() >= len(on_ground) and not world.trunk_on_ground(), kind


# --- the batched step is the per-tick firmware, bit for bit --------------------------------


def _reference_step(world: World, dt: float = 0.01) -> None:
    """The step as the servo model defines it: every physics step `tick()` computes the joint
    torque and a plain torque motor applies it."""
    m, d, s = world.model, world.data, world.servos
    m.actuator_gainprm[:, 0] = 1.0
    m.actuator_biasprm[:, :] = 0.0
    m.actuator_forcelimited[:] = False
    s.latch()
    torque = np.zeros(len(STAND_Q))
    for _ in range(int(round(dt / world.timestep))):
        if world._gather is not None:
            world._gather()
        s.tick(world._q, world._qd, torque)
        d.ctrl[:] = torque
        mujoco.mj_step(m, d)
    mujoco.mj_kinematics(m, d)
    world._refresh_state()
    s.settle(dt, world._q, world._qd)


@pytest.mark.parametrize("effects", [(), ("torque_limit:femur:0.3", "gain:tibia:0.6", "delay:all:0.02"),
                                     ("backlash:tibia:0.1", "spring:femur:0.3,0.5")],
                         ids=["vanilla", "capped-delayed", "backlash"])
def test_the_batched_step_equals_the_per_tick_servo_reference(effects):
    effects = [parse_effect(e, ROBOT) for e in effects]
    fast, reference = (World(ROBOT, terrain=Rough(seed=1), effects=effects) for _ in range(2))
    for world in (fast, reference):
        world.reset(STAND_Q, ROBOT.gait.stand_height + ROBOT.foot_radius + 0.002)
        world.servos.moving_speed[:6] = 150  # the speed regulator on one leg pair's joints
    for i in range(120):
        for world in (fast, reference):
            world.set_goals(_goals(0.01 * i))
        fast.step(0.01)
        _reference_step(reference)
        assert np.array_equal(fast.data.qpos, reference.data.qpos), i
        assert np.array_equal(fast.measured(), reference.measured()), i
    for name in ("present_load", "present_speed", "current", "temperature", "error", "torque"):
        assert np.array_equal(getattr(fast.servos, name), getattr(reference.servos, name)), name
    assert fast.servos.current.max() > 0  # the heat was booked


def test_the_world_step_is_deterministic():
    runs = []
    for _ in range(2):
        world = World(ROBOT, terrain=Rough(seed=3))
        world.reset(STAND_Q, ROBOT.gait.stand_height + ROBOT.foot_radius + 0.002)
        trace = []
        for i in range(150):
            world.set_goals(_goals(0.01 * i))
            world.step(0.01 if i % 3 else 0.005)  # batches of different lengths
            trace.append(np.concatenate([world.data.qpos, world.contacts(), world.servos.current]))
        runs.append(np.array(trace))
    assert np.array_equal(runs[0], runs[1])
