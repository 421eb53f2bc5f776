"""What the gap diagnosis's leg plant copies from the physics engine, checked against the MuJoCo
that runs (3.17 and 4.2 are verified, docs/design/gap-leg-plant.md, "Engines"): the soft
constraints of lab/gap/soft_constraints.py (frictionloss and the backlash tooth: their
reference acceleration and regulariser, as MuJoCo computes them for the world's model) and the
world's solver switches (hal/emulator/world.py). A MuJoCo release that changed one of these
would make the plant replay a different physics than the world's without any test failing
elsewhere; this names it. Fast: one model, one mj_forward."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from gait.robot import LEG_NAMES, load_robot
from hal.emulator.effects import parse_effect
from hal.emulator.world import PLAY_DAMPING as WORLD_PLAY_DAMPING
from hal.emulator.world import World
from lab.gap import soft_constraints as sc
from lab.gap.leg_physics import PLAY_DAMPING

PEN = 4e-4  # rad into the tooth: inside solimp's transition width (1 mrad), where the shape counts


@pytest.fixture(scope="module")
def loose_world():
    world = World(load_robot(), block=True, effects=(parse_effect("backlash:tibia:0.1"),))
    m, d = world.model, world.data
    play = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "LF_tibia_play")
    d.qpos[m.jnt_qposadr[play]] = m.jnt_range[play, 1] + PEN
    d.qvel[:] = np.linspace(-0.4, 0.5, m.nv)
    mujoco.mj_forward(m, d)
    return world, play


def _rows(d, kind):
    return [i for i in range(d.nefc) if d.efc_type[i] == kind]


def test_frictionloss_is_the_plants_soft_friction(loose_world):
    world, _ = loose_world
    m, d = world.model, world.data
    rows = _rows(d, mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
    assert len(rows) == 18  # the gear friction of every motor joint
    for i in rows:
        dof = d.efc_id[i]
        assert d.efc_aref[i] == pytest.approx(-sc.SOFT_B * d.efc_vel[i], rel=1e-12)
        assert d.efc_R[i] == pytest.approx((1 - sc.SOFT_IMPEDANCE) / sc.SOFT_IMPEDANCE * m.dof_invweight0[dof], rel=1e-12)


def test_the_backlash_tooth_is_the_plants_tooth(loose_world):
    world, play = loose_world
    m, d = world.model, world.data
    (i,) = _rows(d, mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
    assert d.efc_id[i] == play and d.efc_pos[i] == pytest.approx(-PEN)
    imp = float(sc.tooth_impedance(PEN))
    assert 0.9 < imp < 0.95  # the transition, not one of its ends
    dof = m.jnt_dofadr[play]
    assert d.efc_R[i] == pytest.approx((1 - imp) / imp * m.dof_invweight0[dof], rel=1e-12)
    assert d.efc_aref[i] == pytest.approx(-sc.TOOTH_B * d.efc_vel[i] - sc.TOOTH_K * imp * d.efc_pos[i], rel=1e-12)
    assert m.dof_damping[dof] == PLAY_DAMPING == WORLD_PLAY_DAMPING


@pytest.mark.parametrize("block", [True, False])
def test_the_worlds_solver_switches_hold(block):
    m = World(load_robot(), block=block).model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    # one island pass off on the free robot only (one kinematic tree); the block's legs are six
    assert bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND) == (not block)
    # World.step copies sensordata[:25] per physics step: 7 contact flags, then 18 actuator forces
    types = [mujoco.mjtSensor(t) for t in m.sensor_type]
    assert types == [mujoco.mjtSensor.mjSENS_CONTACT] * (len(LEG_NAMES) + 1) + [mujoco.mjtSensor.mjSENS_ACTUATORFRC] * 18
    assert m.nsensordata == len(LEG_NAMES) + 1 + 18
    assert (m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE).all()
