"""`scarab calibrate`: the oe model calibrated offline, with the full fit, on a log of swings in
the air (the daemon's, or any), levels from the log's own held-out descents; and `scarab train`,
which never uses our world unless asked and says where its levels came from."""
from __future__ import annotations

import json

import numpy as np
import pytest

from estimator import model_store
from estimator.oe import FreeRunModel, descent_residuals, split_swings
from estimator.oe_decision import FootLever, calibrate
from estimator.registry import DEFAULT_OE_MODEL
from gait.robot import LEG_NAMES, load_robot
from lab.logio import JointLog, read_log, write_log
from scarabd.calibration import LOG_NAME, MIN_SWINGS, CalibrationRequest, fit_job, model_name, plan_job

ROBOT = load_robot()
LEVER = FootLever.from_robot(ROBOT)
FAST = ("--max-nfev", 8)  # the fit's iterations: enough to exercise it, quick


def record_on_the_block(out, legs=("LF", "RM"), swings=MIN_SWINGS):
    """What `scarabctl calibrate` writes, recorded here on the world's block (the trunk fixed, as
    lifted): the daemon's programs, row k = the goal sent in tick k and the position read in tick
    k; then the daemon's own fit and files."""
    from gait.controller import Controller
    from estimator.threshold import ThresholdEstimator
    from hal.emulator.world import World

    world = World(ROBOT, block=True)
    c = Controller(ROBOT, ThresholdEstimator())
    feet = c.stand_feet()
    hold = np.concatenate([c.kin[k].ik_nearest_body(feet[k]) for k in range(6)])
    world.reset(hold, body_height=0.30)
    req = CalibrationRequest(tuple(LEG_NAMES.index(leg) for leg in legs), swings, str(out), True, False, "stand",
                             "2026-12-20T00:00:00Z", "emulator")
    programs = plan_job(ROBOT, req, hold)
    goals, tick = hold.copy(), 0
    for prog in programs:
        j = slice(3 * prog.leg, 3 * prog.leg + 3)
        for i in range(prog.ticks):
            r = prog.row[i]
            if r >= 0:
                prog.t[r], prog.set[r], prog.meas[r] = tick * 0.01, prog.goals[i], world.measured()[j]
            goals[j] = prog.goals[i]
            world.set_goals(goals)
            world.step(0.01)
            tick += 1
    return fit_job(req, programs, (ROBOT.femur.length, ROBOT.tibia.length), str(DEFAULT_OE_MODEL))


@pytest.fixture(scope="module")
def daemon_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("daemon")
    record_on_the_block(out)
    return out / LOG_NAME


def _held_out_levels(model, log, path, leg):
    from lab.cli.calibrate import descending_column, swings_of

    desc = descending_column(str(path), len(log))
    part = log.select_leg(leg)
    swings, _ = swings_of(part, desc[log.leg == leg], ROBOT, leg)
    _, held = split_swings(len(swings))
    return calibrate(*descent_residuals(model, [swings[i] for i in held], LEVER)), [swings[i] for i in held]


def test_calibrate_a_daemon_log_with_the_full_fit(daemon_log, tmp_path, scarab):
    out = tmp_path / "lf.model"
    assert scarab("calibrate", daemon_log, "--leg", "LF", "-o", out, "--json", tmp_path / "c.json", *FAST) == 0
    log = read_log(daemon_log)
    model = FreeRunModel.load(out)
    stored = model_store.load_model(out)
    assert model.leg == "LF" and stored.data_sha256 == log.sha256()
    assert model.levels_source == "robot-air-swings" and model.provenance["log_sha256"] == log.sha256()
    assert model.meta["fit"].startswith("lab.training.freerun_fit") and model.meta["descents"] == "descending column"
    again, held = _held_out_levels(model, log, daemon_log, "LF")
    for name in ("drift", "cusum_h", "r_max"):  # the levels: the log's own held-out descents
        assert np.array_equal(getattr(again, name), getattr(model.calibration, name)), name
    res = np.concatenate(descent_residuals(model, held, LEVER)[0])
    assert np.sqrt(np.mean(res**2, axis=0))[1:].max() < 0.006  # fitted to the leg's swings
    summary = json.loads((tmp_path / "c.json").read_text())
    assert summary["schema"] == "scarab-calibrate/1" and summary["levels_source"] == "robot-air-swings"
    leg = summary["legs"]["LF"]
    assert leg["swings"] == MIN_SWINGS and leg["fit_swings"] + leg["held_out_swings"] == MIN_SWINGS
    assert leg["model"] == str(out) and summary["spec"] is None


def test_every_leg_of_a_log_into_a_folder_as_the_daemon_names_them(daemon_log, tmp_path, scarab, error_line, capsys):
    assert scarab("calibrate", daemon_log, "-o", tmp_path / "models", *FAST) == 0
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == [model_name("LF"), model_name("RM")]
    capsys.readouterr()  # a slow fit prints progress lines; the error below must be the one line after them
    (tmp_path / "file").write_text("")
    assert scarab("calibrate", daemon_log, "-o", tmp_path / "file", *FAST) == 2
    assert "names a folder" in error_line()


def test_a_log_from_elsewhere_without_the_descending_column(tmp_path, scarab):
    """Our world's block swings (lab.training.air_calibration): no leg column, no `descending`:
    the descents come from each swing's apex and the levels are labelled as the log's."""
    from lab.training.air_calibration import collect_air_swings

    write_log(tmp_path / "air.csv", collect_air_swings(ROBOT, "RF", 6, seed=3))
    assert scarab("calibrate", tmp_path / "air.csv", "--leg", "RF", "-o", tmp_path / "rf.model", *FAST) == 0
    model = FreeRunModel.load(tmp_path / "rf.model")
    assert model.levels_source == "log-air-swings" and model.meta["descents"] == "apex of the goals"
    assert model.leg == "RF" and model.meta["held_out_swings"] == 2


def _few_swings(daemon_log, tmp_path, n):
    log = read_log(daemon_log).select_leg("LF")
    (a, _), (_, b) = log.segment_bounds()[0], log.segment_bounds()[n - 1]
    part = log.take(slice(a, b))
    path = tmp_path / "few.csv"
    write_log(path, JointLog(dict(part.meta), part.t, part.leg, part.joints, part.set, part.meas, None))
    return path


def test_calibrate_refuses_bad_input_with_one_line_and_writes_nothing(daemon_log, tmp_path, scarab, error_line):
    out = tmp_path / "m.model"
    assert scarab("calibrate", daemon_log, "--leg", "XX", "-o", out) == 2
    assert "unknown leg 'XX'" in error_line()
    assert scarab("calibrate", daemon_log, "--leg", "RR", "-o", out) == 2
    assert "no rows of leg RR" in error_line()
    assert scarab("calibrate", _few_swings(daemon_log, tmp_path, 2), "-o", out) == 2
    assert "need at least 3" in error_line()
    assert scarab("calibrate", daemon_log, "--leg", "LF", "--max-nfev", 0, "-o", out) == 2
    assert "--max-nfev" in error_line()
    bad = tmp_path / "bad.csv"
    text = daemon_log.read_text().splitlines()
    fields = text[5].split(",")
    fields[-2] = "7"  # a descending flag that is neither 0 nor 1
    text[5] = ",".join(fields)
    bad.write_text("\n".join(text) + "\n")
    assert scarab("calibrate", bad, "--leg", "LF", "-o", out) == 2
    assert "descending must be 0 or 1" in error_line()
    assert scarab("calibrate", daemon_log, "--leg", "LF", "-o", tmp_path / "nodir" / "m.model") == 2
    assert "does not exist" in error_line()
    assert not out.exists()


# --- scarab train: never our world unless asked ------------------------------------------------------


@pytest.fixture(scope="module")
def free_log(tmp_path_factory, scarab):
    d = tmp_path_factory.mktemp("train")
    assert scarab("collect", "--targets", 8, "--step", "1mm", "--seed", 2, "-o", d / "free.csv") == 0
    return d / "free.csv"


def test_train_sets_the_levels_on_held_out_windows_of_the_log_by_default(free_log, tmp_path, scarab, capsys):
    assert scarab("train", free_log, "--kind", "oe", "-o", tmp_path / "oe.model", "--json", tmp_path / "t.json") == 0
    assert "(levels: log-holdout)" in capsys.readouterr().out
    model = FreeRunModel.load(tmp_path / "oe.model")
    assert model.levels_source == "log-holdout" and model.provenance["air_swings"] == 0
    assert model.meta["calibration"] == "held-out random-target windows" and model.meta["air_swings"] == 0
    summary = json.loads((tmp_path / "t.json").read_text())
    assert summary["levels_source"] == "log-holdout"


def test_train_uses_our_simulated_world_only_when_asked_and_says_so(free_log, tmp_path, scarab):
    assert scarab("train", free_log, "--kind", "oe", "--air-swings", 4, "-o", tmp_path / "sim.model") == 0
    model = FreeRunModel.load(tmp_path / "sim.model")
    assert model.levels_source == "simulated-air-swings" and model.provenance["air_swings"] == 4
    assert model.meta["calibration"] == "air-swing descents"


def test_train_help_says_the_air_swings_are_simulated(capsys):
    from lab.cli import toolbox

    with pytest.raises(SystemExit):
        toolbox.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "SIMULATED in our world" in text and "default 0: never our world" in text
