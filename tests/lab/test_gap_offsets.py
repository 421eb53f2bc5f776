"""The two offsets of the effect vocabulary, in the world and in the leg plant of `scarab gap`,
and the diagnosis telling them apart from each other and from a spring.

* `offset`: the link sits off its reading (a horn slipped on its spline). The firmware's loop and
  the reported reading agree, so at rest set minus measured stays ~0; only the gravity load at a
  given reading changes.
* `reading_offset`: only the reported angle is shifted. The loop servos the true angle to the
  goal, so at rest set minus measured is a constant bias of minus the offset.

The world (hal/emulator) and the plant (lab/gap/leg_plant.py) must mean the same by each name:
the same effect in both gives matching traces. The diagnosis tests make world logs of the
withheld suite's size and are slow."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hal.ax12 import RAD_PER_TICK
from lab.datasets import DatasetSpec, collect, write_dataset
from lab.gap import withheld
from lab.gap.fit import residuals
from lab.gap.leg_plant import LegPlant
from lab.gap.plant import Segment
from tests.lab.gap_synth import lagging_leg_segments
from lab.gap.segments import make_segments
from lab.logio import read_log

READING = ("reading_offset", "tibia", 0.04)  # the size of the report: a tibia reading 0.04 rad off
LINK = ("offset", "femur", 0.25)  # a slipped horn, large enough for its gravity load to show


@pytest.fixture(scope="module")
def plant():
    return LegPlant()


def _site(plant, effect, joint):
    return next(s for s in plant.effect_sites() if s.key == f"{effect}:{joint}")


def _shifted(segments, shift):
    return [Segment(s.set, s.meas + shift, s.t0, s.info, s.before_set, s.before_meas + shift) for s in segments]


@pytest.mark.parametrize("with_play", [False, True])
def test_a_reading_offset_shifts_the_report_and_not_the_loop(plant, with_play):
    # Readings shifted by the offset, replayed with it: the replay of the unshifted readings,
    # shifted (the start state and, with a backlash, the history fit see the loop's reading).
    segs = lagging_leg_segments(6, 30)
    shift = np.array([0.0, 0.0, 0.05])
    base = [(_site(plant, "backlash", "femur"), [0.08])] if with_play else []
    plain = plant.simulate(segs, {}, base)
    moved = plant.simulate(_shifted(segs, shift), {}, base + [(_site(plant, "reading_offset", "tibia"), [0.05])])
    for a, b in zip(plain, moved):
        np.testing.assert_allclose(b[1:], a[1:] + shift, atol=1e-9)
    # ... and a set's replay does not depend on the sets sharing its pass
    sets = [base, base + [(_site(plant, "reading_offset", "tibia"), [0.05])],
            base + [(_site(plant, "offset", "femur"), [-0.1])]]
    together = plant.simulate_many(segs, {}, sets)
    for effects, sims in zip(sets, together):
        for a, b in zip(sims, plant.simulate_many(segs, {}, [effects])[0]):
            np.testing.assert_array_equal(a, b)


def test_a_link_offset_keeps_the_loop_on_the_reading(plant):
    # The loop closes on the same reading the host sees: at rest the replay sits at the goal,
    # as without the offset, whichever way the link sits (the gravity load differs by a tick
    # at most); a reading offset of the same size sits off the goal by the offset.
    segs = [Segment(np.tile([0.1, -0.2, 0.6], (150, 1)), np.tile([0.1, -0.2, 0.6], (150, 1)), 0.0, {})]
    for effect, expect in (("offset", 0.0), ("reading_offset", 0.1)):
        sim = plant.simulate(segs, {}, [(_site(plant, effect, "femur"), [0.1])])[0]
        assert sim[-50:, 1].mean() - (-0.2) == pytest.approx(expect, abs=1.5 * RAD_PER_TICK), effect


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("gap-offsets")
    out = {}
    for name, effects in (("vanilla", ()), ("reading_offset", (":".join(map(str, READING)),)),
                          ("offset", (":".join(map(str, LINK)),))):
        path = root / f"{name}.csv"  # the same commands in each, with a rest at every target
        write_dataset(path, collect(DatasetSpec(name, targets=6, seed=5, rest_probability=1.0, effects=effects)))
        out[name] = read_log(path)
    return out


def _at_rest(segs, sims=None):
    """Mean set minus measured (and, with `sims`, set minus simulated) over rows whose goal has
    been still for 20 rows."""
    world, sim = [], []
    for i, s in enumerate(segs):
        still = np.all(np.abs(np.diff(s.set, axis=0)) < 1e-12, axis=1)
        run = np.zeros(len(s), dtype=int)
        for k in range(1, len(s)):
            run[k] = run[k - 1] + 1 if still[k - 1] else 0
        rows = run >= 20
        world.append(s.set[rows] - s.meas[rows])
        if sims is not None:
            sim.append(s.set[rows] - sims[i][rows])
    world = np.concatenate(world)
    assert len(world) >= 20
    return world.mean(axis=0), (np.concatenate(sim).mean(axis=0) if sims is not None else None)


@pytest.mark.parametrize("case", [READING, LINK], ids=["reading_offset", "offset"])
def test_the_world_and_the_plant_mean_the_same_by_each_offset(plant, short_logs, case):
    effect, joint, value = case
    other = "offset" if effect == "reading_offset" else "reading_offset"
    j = plant.joints.index(joint)
    # Segment 0 is left out: the world starts the link at the first goal and the loop then pulls
    # it off by a link offset, a start the plant (which takes the measured state as settled)
    # does not replay.
    segs = make_segments(short_logs[effect])[1:]
    right = plant.simulate(segs, {}, [(_site(plant, effect, joint), [value])])
    wrong = plant.simulate(segs, {}, [(_site(plant, other, joint), [value])])
    plain = plant.simulate(segs, {}, [])
    rms = lambda sims: np.sqrt(np.mean(residuals(sims, segs) ** 2, axis=0))  # noqa: E731
    assert np.all(rms(right) < 0.4 * RAD_PER_TICK), rms(right)  # the rounding alone: 0.29
    assert rms(right)[j] < 0.8 * rms(plain)[j], (rms(right), rms(plain))  # the link offset too
    assert rms(wrong)[j] > 0.7 * abs(value), rms(wrong)
    # at rest, against the same commands without the effect: a reading offset is a bias of minus
    # the offset, a link offset none (the gravity load it moves stays inside the dead band)
    world, sim = _at_rest(segs, right)
    vanilla, _ = _at_rest(make_segments(short_logs["vanilla"])[1:])
    bias = -value if effect == "reading_offset" else 0.0
    assert world[j] - vanilla[j] == pytest.approx(bias, abs=RAD_PER_TICK), (world, vanilla)
    assert sim[j] == pytest.approx(world[j], abs=0.5 * RAD_PER_TICK), (sim, world)


# --- the diagnosis (slow: the withheld suite's logs and reference) ------------------------------

@pytest.fixture(scope="module")
def suite(tmp_path_factory, withheld_reference):
    root = tmp_path_factory.mktemp("gap-offsets-suite")
    shutil.copyfile(withheld_reference[0], root / "reference.csv")  # what ensure_reference writes
    return root, withheld_reference[1]  # withheld.calibration_for on it (tests/conftest.py)


def _diagnose(suite, name, spec, seed):
    """The verdict on a suite-sized world log with one effect: (status, [(effect, site, params)],
    held-out shrink, candidates)."""
    from lab.gap.diagnose import diagnose

    root, calibration = suite
    log = withheld.ensure_log(withheld.Case(name, (spec,), (), seed), root)
    r = diagnose(LegPlant(), read_log(log), read_log(root / "reference.csv"), calibration=calibration,
                 target_name=name).result
    v = r["verdict"]
    return v["status"], [(e["effect"], e["site"], e["params"]) for e in v["effects"]], v["shrink"], r["candidates"]


@pytest.mark.slow
def test_a_tibia_reading_offset_is_named_a_reading_offset_not_a_spring(suite):
    # Before the plant had a reading offset, this constant bias was named a spring whose rest
    # angle sat at the bound (a constant torque), at ~88 % shrink.
    status, effects, shrink, candidates = _diagnose(suite, "reading_tibia", "reading_offset:tibia:0.04", 5101)
    assert status == "named" and [(e, s) for e, s, _ in effects] == [("reading_offset", "tibia")], (status, effects)
    assert effects[0][2]["offset"] == pytest.approx(0.04, abs=0.5 * RAD_PER_TICK)
    assert shrink >= 0.9, shrink
    spring = next(c for c in candidates if c["effect"] == "spring" and c["site"] == "tibia")
    assert spring["shrink"] < shrink


@pytest.mark.slow
def test_a_slipped_femur_horn_is_named_a_link_offset(suite):
    # A link offset shows only through the gravity load: at the withheld suite's 0.05-0.2 rad
    # the gap stays under the 0.77 mrad "something to explain" (verdict `none`); at 0.4 rad
    # it is ~1.1 mrad, and the load it moves is what the fit finds.
    status, effects, shrink, _ = _diagnose(suite, "link_femur", "offset:femur:0.4", 5105)
    assert status == "named" and [(e, s) for e, s, _ in effects] == [("offset", "femur")], (status, effects)
    assert effects[0][2]["offset"] == pytest.approx(0.4, abs=0.1)
    assert shrink >= 0.5, shrink
