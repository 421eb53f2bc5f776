"""The leg plant's ladder of structures (lab/gap/ladder.py `leg_rungs`, the structure keys of
lab/gap/leg_plant.py): at its neutral point the plant replays exactly what it did before the
ladder, and on a reference made by the plant itself with a structure that is not the robot
description's, the ladder finds that structure and cuts the floor M1 leaves. Synthetic leg
runs (no world), a few seconds each."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gait.robot import JOINT_NAMES
from lab.gap import ladder as L
from lab.gap.fit import calibrate, residuals
from lab.gap.leg_plant import STRUCTURE_DEFAULTS, LegPlant
from lab.gap.plant import Segment
from lab.gap.segments import make_segments, split
from lab.logio import JointLog
from tests.lab.gap_synth import commands, lagging_leg_segments, site_of

M1_TRUTH = {"torque_scale": 0.9, "damping": 0.25, "friction": 0.08, "delay": 0.0}


@pytest.fixture(scope="module")
def plant():
    return LegPlant()


def leg_log(plant, n: int, calibration, seed: int = 0) -> JointLog:
    """The leg plant's own free run over swings and smoothed steps of every joint, read
    through the 10-bit potentiometer's grid."""
    g = np.column_stack([commands(n, plant.period, seed + j) for j in range(3)])
    goal = np.column_stack([0.35 * g[:, 0], -0.4 + 0.35 * g[:, 1], 0.9 + 0.4 * g[:, 2]])
    seg = Segment(goal, np.tile(goal[:1], (n, 1)), 0.0, {})
    y = plant.simulate([seg], dict(calibration), [])[0]
    meas = np.round(y / plant.resolution) * plant.resolution
    return JointLog({"period": f"{plant.period:g}", "source": "synthetic"}, np.arange(n) * plant.period, None,
                    tuple(JOINT_NAMES), goal, meas)


def test_the_leg_rungs_follow_the_issue_and_read_only_plant_keys(plant):
    rungs = L.rungs_for(plant)
    assert [r.name for r in rungs] == ["compliance", "armature", "stribeck", "load", "directional", "backlash"]
    for rung in rungs:
        assert set(rung.keys) <= set(STRUCTURE_DEFAULTS)
    off = LegPlant()
    off.learn_structure = False
    assert L.rungs_for(off) == ()


def test_at_the_neutral_point_the_plant_replays_bit_for_bit_as_before(plant):
    """Every structure key at its neutral value (or absent) takes the replay's old code path:
    the same numbers bit for bit, with and without play; and the ladder's M1 rung with the old
    calibration's evaluation budget is the old calibration exactly."""
    segs = lagging_leg_segments(3, 40, seed=2)
    cal = {"torque_scale": 0.95, "damping": 0.17, "friction": 0.08, "delay": 0.004}
    sets = [[], [(site_of(plant, "gain:tibia"), [1.3])], [(site_of(plant, "backlash:tibia"), [0.11])],
            [(site_of(plant, "backlash:coxa"), [0.05]), (site_of(plant, "coulomb_friction:femur"), [0.03])]]
    plain = plant.simulate_many(segs, cal, sets)  # the play's start state fitted on the 30 rows before
    neutral = plant.simulate_many(segs, dict(cal, **STRUCTURE_DEFAULTS), sets)
    registers = dict(cal, compliance_margin=1.0, compliance_slope=32.0, punch=32.0)  # the robot's own
    same = plant.simulate_many(segs, registers, sets)
    for a, b, c in zip(plain, neutral, same):
        assert all(np.array_equal(x, y) and np.array_equal(x, z) for x, y, z in zip(a, b, c))
    fit_part, held_part = split(lagging_leg_segments(6, 60, seed=2))
    old, _ = calibrate(plant, fit_part)
    rec = L.fit_ladder(plant, fit_part, held_part, rungs=[], nfev=10)
    assert rec["m1"]["params"] == old and rec["winner"]["structure"] == "M1"


def test_each_structure_changes_the_replay_and_stays_finite(plant):
    segs = [Segment(s.set, s.meas, s.t0, {}) for s in lagging_leg_segments(2, 40, seed=3)]  # no history: cheap
    base = plant.simulate(segs, M1_TRUTH, [])
    for extra in ({"stribeck": 0.1, "stribeck_v": 0.1}, {"load_mu": 0.1}, {"load_mu": 0.1, "load_mu_ext": 0.2},
                  {"compliance_slope": 64.0}, {"backlash": 0.01}, {"backlash": 0.01, "stribeck": 0.1, "load_mu": 0.1},
                  {"armature": 0.7}, {"armature": 1.4, "backlash": 0.01}):
        for eff in ([], [(site_of(plant, "backlash:tibia"), [0.1])]):
            sim = plant.simulate(segs, dict(M1_TRUTH, **extra), eff)
            assert all(np.isfinite(s).all() for s in sim), extra
            assert any(not np.array_equal(s, b) for s, b in zip(sim, base)), extra


def test_structure_keys_out_of_range_are_refused_not_replayed(plant):
    segs = lagging_leg_segments(1, 20)
    for bad in ({"stribeck": -0.1}, {"stribeck_v": 0.0}, {"load_mu": -1.0}, {"backlash": -0.01}, {"armature": 0.0},
                {"armature": float("nan")},
                {"compliance_slope": 0.0}, {"compliance_margin": float("inf")}, {"punch": 5000.0}, {"bogus": 1.0}):
        with pytest.raises(ValueError):
            plant.simulate(segs, dict(M1_TRUTH, **bad), [])


def _ladder(plant, log, rungs):
    params, held, rec = L.ladder_calibration(plant, make_segments(log), rungs=[r for r in L.rungs_for(plant)
                                                                                if r.name in rungs])
    json.dumps(rec, allow_nan=False)
    return params, rec


@pytest.mark.slow
def test_a_stiffer_compliance_slope_in_the_reference_is_learned_and_cuts_the_floor(plant):
    """A reference whose firmware runs compliance slope 64 (the robot description says 32):
    the compliance rung wins, with slope 64, and cuts the floor M1 leaves by half or more."""
    truth = {"compliance_slope": 64.0}  # the rest nominal
    params, rec = _ladder(plant, leg_log(plant, 2400, truth, seed=1), {"compliance"})
    rows = {r["rung"]: r for r in rec["structures"]}
    assert rows["compliance"]["accepted"] and "compliance" in rec["winner"]["rungs"]
    assert params["compliance_slope"] == 64.0
    assert rec["floor_rad"] < 0.5 * rows["M1"]["held_rmse_rad"]
    assert not rec["provisional"] and rows["M1"]["held_rmse_rad"] > rec["floor_rad"]


def test_stribeck_friction_in_the_reference_is_learned(plant):
    truth = dict(M1_TRUTH, stribeck=0.12, stribeck_v=0.1)
    params, rec = _ladder(plant, leg_log(plant, 3000, truth, seed=2), {"stribeck"})
    rows = {r["rung"]: r for r in rec["structures"]}
    assert rows["stribeck"]["accepted"]
    assert params["stribeck"] == pytest.approx(0.12, rel=0.5)
    assert rec["floor_rad"] < 0.95 * rows["M1"]["held_rmse_rad"]


def test_a_lighter_rotor_in_the_reference_is_learned(plant):
    """A reference whose servos' rotors have 0.7 of the robot description's inertia (a unit
    unlike the datasheet's; the test realities draw 0.64-1.6): the armature rung wins, near
    0.7, and lowers the floor M1 leaves."""
    truth = dict(M1_TRUTH, armature=0.7)
    params, rec = _ladder(plant, leg_log(plant, 3000, truth, seed=4), {"armature"})
    rows = {r["rung"]: r for r in rec["structures"]}
    assert rows["armature"]["accepted"] and "armature" in rec["winner"]["rungs"]
    assert params["armature"] == pytest.approx(0.7, rel=0.1)
    assert rec["floor_rad"] < rows["M1"]["held_rmse_rad"]
