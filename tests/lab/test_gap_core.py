"""`scarab gap` framework and the fast SCARAB leg plant (issue 7): the plant replays the MuJoCo
world's logs to within the sensor's resolution, effects in the plant reproduce the world's,
segmentation never spans a gap, bad input gets a clear error. The withheld-effect suite is in
tests/test_gap_withheld.py (slow)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lab.datasets import DatasetSpec, collect, write_dataset
from lab.gap import checks
from lab.gap.fit import grid_search, least_squares_fit, residuals, zoom_search
from lab.gap.leg_plant import LegPlant
from lab.gap.plant import ParamSpec, Plant, Segment
from lab.gap.segments import make_segments, split
from lab.logio import JointLog, read_log
from hal.ax12 import RAD_PER_TICK

FLOOR = RAD_PER_TICK / np.sqrt(12)  # RMS of a 10-bit reading's rounding


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("gap")
    out = {}
    for name, effects in (("vanilla", ()), ("spring", ("spring:femur:0.25,-0.8",)), ("delay", ("delay:all:0.03",))):
        path = root / f"{name}.csv"
        write_dataset(path, collect(DatasetSpec(name, targets=6, seed=5, effects=effects)))
        out[name] = path
    return out


@pytest.fixture(scope="module")
def plant():
    return LegPlant()


def _rmse(plant, log, effects=()):
    segs = make_segments(log)
    r = residuals(plant.simulate(segs, {}, list(effects)), segs)
    return np.sqrt(np.mean(r * r, axis=0))


def _site(plant, key):
    return next(s for s in plant.effect_sites() if s.key == key)


def test_leg_plant_is_a_plant_with_valid_parameter_spaces(plant):
    assert isinstance(plant, Plant)
    keys = [s.key for s in plant.effect_sites()]
    assert len(keys) == len(set(keys))
    for effect in ("payload", "spring", "backlash", "coulomb_friction", "viscous_friction", "gain",
                   "torque_limit", "delay", "offset"):
        assert any(k.startswith(effect + ":") for k in keys), effect
    with pytest.raises(ValueError):
        ParamSpec("x", 0.0, 1.0, 2.0)


def test_replay_starts_from_the_measured_state_and_batches_exactly(plant, logs):
    log = read_log(logs["vanilla"])
    segs = make_segments(log)[:4]
    one = plant.simulate(segs, {}, [])
    assert [o.shape for o in one] == [s.meas.shape for s in segs]
    assert all(np.array_equal(o[0], s.meas[0]) for o, s in zip(one, segs))
    site = _site(plant, "gain:tibia")
    many = plant.simulate_many(segs, {}, [[], [(site, [0.5])]])
    assert all(np.array_equal(a, b) for a, b in zip(many[0], one))
    alone = plant.simulate(segs, {}, [(site, [0.5])])
    assert all(np.array_equal(a, b) for a, b in zip(many[1], alone))


def test_fast_plant_replays_the_world_to_the_sensor_resolution(plant, logs):
    """The diagnosis is only as good as the plant: on a vanilla world log the free-run replay
    error is the 10-bit reading's rounding noise, within 25 %."""
    rmse = _rmse(plant, read_log(logs["vanilla"]))
    assert (rmse < 1.25 * FLOOR).all(), rmse


@pytest.mark.parametrize("name,key,values", [("spring", "spring:femur", [0.25, -0.8]), ("delay", "delay:all", [0.03])])
def test_the_plant_effect_reproduces_the_world_effect(plant, logs, name, key, values):
    log = read_log(logs[name])
    before = _rmse(plant, log)
    after = _rmse(plant, log, [(_site(plant, key), values)])
    assert before.max() > 3 * FLOOR  # the effect is visible
    assert (after < 1.3 * FLOOR).all(), (before, after)


def test_grid_and_least_squares_recover_a_spring(plant, logs):
    segs = make_segments(read_log(logs["spring"]))[:6]
    site = _site(plant, "spring:femur")
    start = zoom_search(plant, segs, {}, [], grid_search(plant, segs, {}, [], [site]), [site])[0]  # as diagnose does
    fitted = least_squares_fit(plant, segs, {}, [], [site], start.effects[0][1], max_nfev=10)
    k, rest = fitted.effects[0][1]
    # over the femur angles the data visits, the fitted spring pulls like the true one (k and
    # rest trade off against each other when the range is small; the torque does not)
    q = np.linspace(*np.percentile(np.concatenate([s.meas[:, 1] for s in segs]), [5, 95]), 5)
    true = -0.25 * (q + 0.8)
    assert np.abs(-k * (q - rest) - true).max() < 0.15 * np.abs(true).max(), (k, rest)


def test_segments_never_span_a_time_gap_and_the_split_interleaves():
    n = 500
    t = np.arange(n) * 0.01
    t[250:] += 1.0  # a pause
    q = np.zeros((n, 3))
    log = JointLog({"period": "0.01", "source": "test"}, t, None, ("coxa", "femur", "tibia"), q, q)
    segs = make_segments(log, 100)
    assert [len(s) for s in segs] == [100, 100, 50, 100, 100, 50]
    assert all(np.all(np.diff(s.t0 + np.arange(len(s)) * 0.01) > 0) for s in segs)
    fit, held = split(segs)
    assert len(held) == 2 and segs[2] in held and segs[5] in held and not set(map(id, fit)) & set(map(id, held))


def test_segments_carry_the_log_header_and_the_rows_before_them_within_a_run():
    n = 500
    t = np.arange(n) * 0.01
    t[250:] += 1.0  # a pause
    q = np.arange(n, dtype=float)[:, None] * np.ones(3)
    log = JointLog({"period": "0.01", "source": "bench day 2", "kp": "32"}, t, None, ("coxa", "femur", "tibia"), q, q)
    segs = make_segments(log, 100)
    assert all(s.info["source"] == "bench day 2" and s.info["kp"] == "32" for s in segs)
    assert [s.info["row"] for s in segs[:2]] == ["0", "100"]
    assert len(segs[0].before_set) == 0
    assert np.array_equal(segs[1].before_meas[:, 0], np.arange(70, 100))  # HISTORY rows, past only
    assert len(segs[3].before_set) == 0  # the first segment after the pause: no history across it


def test_backlash_replay_finds_the_motor_inside_the_play_from_the_history(plant):
    """The measured start shows the link, not where the motor sits in the play; fitted on the
    rows before each segment, the replay of a limit-cycling loose coxa (the plant's own,
    quantised like the sensor) is at least twice as close as the gravity-side guess."""
    from gait.robot import load_robot
    from hal.emulator.world import standing_pose

    site = _site(plant, "backlash:coxa")
    n = 650
    pose = standing_pose(load_robot())[:3]
    goal = np.tile(pose, (n, 1))
    goal[:, 0] += 0.1 * ((np.arange(n) // 130) % 2)  # steps that set the loose joint cycling
    truth = plant.simulate([Segment(goal, np.tile(pose, (n, 1)), 0.0, {})], {}, [(site, [0.09])])[0]
    log = JointLog({"period": "0.01", "source": "plant"}, np.arange(n) * 0.01, None, plant.joints, goal,
                   np.round(truth / RAD_PER_TICK) * RAD_PER_TICK)
    rmse = {}
    for h in (0, 30):
        segs = make_segments(log, history=h)[1:]
        r = residuals(plant.simulate(segs, {}, [(site, [0.09])]), segs)
        rmse[h] = np.sqrt(np.mean(r[:, 0] ** 2))
    assert rmse[30] < 0.5 * rmse[0], rmse


def test_a_loose_tibias_limit_cycle_is_replayed_with_the_true_play(plant):
    """Near zero gravity load a loose tibia limit-cycles on the servo (the world's, ~0.2 rad
    peak to peak); with the true play the replay of the held-out segments (start state from
    each one's history) removes most of the gap. The plant before the coupled friction-and-
    tooth solve at 1 kHz removed 6 % of it on this log (the withheld suite's backlash#0). A
    cycle that starts inside a segment from a still link is not reproduced (docs/gap.md)."""
    from lab.gap.diagnose import gap_of

    log = collect(DatasetSpec("loose", targets=30, seed=1003, effects=("backlash:tibia:0.117",)))
    segs = split(make_segments(log))[1]
    site = _site(plant, "backlash:tibia")
    before, after = (gap_of(residuals(plant.simulate(segs, {}, e), segs), plant.joints, RAD_PER_TICK)["total"]
                     for e in ([], [(site, [0.117])]))
    assert before > 0.005  # the cycles are there
    assert after < 0.3 * before, (before, after)


def test_checks_catch_missing_joints_short_logs_constant_joints_and_other_legs(logs):
    log = read_log(logs["vanilla"])
    two = JointLog(dict(log.meta), log.t, None, ("coxa", "femur"), log.set[:, :2], log.meas[:, :2])
    with pytest.raises(checks.GapInputError, match="set_tibia"):
        checks.conform(two, ("coxa", "femur", "tibia"), 0.01, "T")
    with pytest.raises(checks.GapInputError, match="too short"):
        checks.check_counts(3, "T", 100)
    still = log.set.copy()
    still[:, 0] = 0.1
    flat = JointLog(dict(log.meta), log.t, None, log.joints, still, np.where(np.arange(3) == 0, 0.1, log.meas))
    assert any("coxa" in w and "never moves" in w for w in checks.signal_warnings(flat, RAD_PER_TICK, "T"))
    pinned = log.meas.copy()
    top = np.percentile(log.meas[:, 2], 80)
    pinned[:, 2] = np.minimum(pinned[:, 2], top)  # a tibia that stops where the command goes on
    sat = JointLog(dict(log.meta), log.t, None, log.joints, log.set, pinned)
    assert any("tibia" in w and "saturates" in w for w in checks.signal_warnings(sat, RAD_PER_TICK, "T"))
    other = JointLog({**log.meta, "leg": "RR"}, log.t, np.full(len(log), "RR"), log.joints, log.set, log.meas)
    assert any("leg RR" in w for w in checks.reference_warnings(log, other))


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, logs, scarab, error_line, monkeypatch):
    bad = tmp_path / "bad.csv"
    bad.write_text("# scarab-log v1 period=0.01 source=x\nt,set_coxa,meas_coxa\n0,0,0\n0.01,0,0\n")
    short = tmp_path / "short.csv"
    lines = Path(logs["vanilla"]).read_text().splitlines()
    short.write_text("\n".join(lines[:300]) + "\n")
    cases = [  # the ones that cross the CLI's own code (`scarab gap` in-process: its main, no interpreter start)
        ([bad], "set_femur"),  # a bench-style log against the leg plant
        ([short, "--json", tmp_path / "short.json"], "too short"),
        ([logs["vanilla"], "--plant", "missing.toml"], "no such file"),
        ([logs["vanilla"], "--json", tmp_path / "no" / "out.json"], "does not exist"),
    ]
    monkeypatch.chdir(tmp_path)  # relative paths resolve where the user stands
    for args, needle in cases:
        assert scarab("gap", *args) == 2, args
        assert needle in error_line(), args  # one line, no traceback
    assert not (tmp_path / "no").exists() and not (tmp_path / "short.json").exists()
