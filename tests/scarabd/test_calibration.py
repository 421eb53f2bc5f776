"""`calibrate`: the robot swings each leg in the air with the gait's own swings while it records;
the oe model is calibrated on that motion off the control thread, written and hot-loaded
(scarabd.calibration, docs/design/calibration.md).

The preconditions and the protocol first (pure), then the state machine on the mirror HAL (its
servos read back the goals exactly, so the record's rows can be checked to the bit), then the
emulated robot in lockstep through the real command path (the lift drill, all six legs, the
model walking rough ground), a leg with a rubber band (the levels are the robot's, not our
world's), and the daemon driven by `scarabctl calibrate --wait` as a user would."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import DAEMON_HAL, is_safety, messages_until
from estimator import model_store
from estimator.oe import FreeRunModel, RecordedSwing, descent_residuals, split_swings
from estimator.oe_decision import FootLever, calibrate
from estimator.registry import DEFAULT_OE_MODEL, make_estimator
from gait.controller import CommandRejected, Controller, LegState, RobotState
from gait.robot import LEG_NAMES, load_robot
from scarabd import commands as proto
from scarabd.calibration import (DEFAULT_SWINGS, LOG_NAME, MAX_SWINGS, MIN_SWINGS, SUMMARY_NAME, InlineJobs, Phase,
                                 ProcessJobs, model_name, refusal, state_dir)
from scarabd.estimator_slots import EstimatorSlots

ROBOT = load_robot()
LEVER = FootLever.from_robot(ROBOT)
needs_world = pytest.mark.skipif(DAEMON_HAL != "emulator", reason="needs the MuJoCo emulator world")
SHIPPED = FreeRunModel.load(DEFAULT_OE_MODEL)


# --- the preconditions and the protocol (pure) ----------------------------------------------------


def _refusal(**kw):
    args = dict(lifecycle="active", torque=True, robot_state=RobotState.HOLDING, trunk="lifted", on_stand=False,
                legs=(0, 1, 2, 3, 4, 5), disabled_leg=None)
    return refusal(**{**args, **kw})


@pytest.mark.parametrize("change, words", [
    ({"lifecycle": "inactive", "torque": False}, "stand it up first"),
    ({"robot_state": RobotState.WALKING, "trunk": "upright"}, "walking: stop it first"),
    ({"robot_state": RobotState.STANDING_UP}, "wait until it stands"),
    ({"robot_state": RobotState.STANDING, "trunk": "upright"}, "not lifted"),
    ({"trunk": "flipped"}, "upside down"),
    ({"disabled_leg": 2, "trunk": "lifted"}, "LR is out of the gait"),
    ({"lost_joints": {4}}, "LM.femur lost"),
    ({"running": True}, "already running"),
])
def test_the_preconditions_refuse_with_one_clear_line(change, words):
    why = _refusal(**change)
    assert why is not None and words in why and "\n" not in why


def test_lifted_or_on_its_stand_it_may_start():
    assert _refusal() is None
    assert _refusal(robot_state=RobotState.STANDING, trunk="upright", on_stand=True) is None
    assert _refusal(disabled_leg=2, legs=(0,)) is None  # another leg is off: LF swings free


RULES = proto.Rules(limits=proto.Limits(1, 1, 1), gaits=("tripod",), modes=("adaptive",),
                    check_estimator=lambda s: None)


def _parse(**args):
    return proto.parse_request(proto.request("test", 1, "calibrate", **args), RULES)


@pytest.mark.parametrize("args, code, words", [
    ({"swings": 5}, proto.Code.OUT_OF_RANGE, f"{MIN_SWINGS}-{MAX_SWINGS}"),
    ({"swings": 10.5}, proto.Code.OUT_OF_RANGE, "whole number"),
    ({"swings": MAX_SWINGS + 1}, proto.Code.OUT_OF_RANGE, "swings per leg"),
    ({"legs": "LF,XX"}, proto.Code.BAD_ARGS, "unknown leg 'XX'"),
    ({"out": "relative/dir"}, proto.Code.BAD_ARGS, "absolute path"),
    ({"on_stand": 1}, proto.Code.BAD_ARGS, "expected true or false"),
])
def test_the_command_refuses_bad_arguments_before_the_loop_sees_them(args, code, words):
    with pytest.raises(proto.CommandError) as exc:
        _parse(**args)
    assert exc.value.code == code and words in exc.value.message, exc.value.message


def test_the_command_refuses_an_output_folder_that_holds_a_calibration_or_is_a_file(tmp_path):
    (tmp_path / LOG_NAME).write_text("")
    (tmp_path / "file").write_text("")
    for out, words in ((tmp_path, "already holds a calibration"), (tmp_path / "file", "not a folder")):
        with pytest.raises(proto.CommandError) as exc:
            _parse(out=str(out))
        assert words in exc.value.message


def test_the_command_defaults():
    req = _parse()
    assert req.args["swings"] == DEFAULT_SWINGS and req.args["leg_indices"] == tuple(range(6))
    assert req.args["out"] is None and req.args["on_stand"] is False and req.args["load"] is True


def test_the_default_output_folder_is_the_daemons_state_folder():
    assert state_dir({"STATE_DIRECTORY": "/var/lib/scarabd"}) == Path("/var/lib/scarabd")  # the systemd unit's
    assert state_dir({"XDG_STATE_HOME": "/home/u/.state"}) == Path("/home/u/.state/scarabd")
    assert state_dir({"HOME": "/home/u"}) == Path("/home/u/.local/state/scarabd")


# --- the model file's provenance ------------------------------------------------------------------


def test_the_shipped_model_says_its_levels_were_simulated_in_our_world():
    stored = model_store.load_model(DEFAULT_OE_MODEL)
    assert stored.levels_source == "simulated-air-swings"  # in the file, not inferred
    assert "simulated" in stored.provenance["levels"] and "not on a robot" in stored.provenance["levels"]
    assert stored.provenance["air_swings"] == 60 and stored.provenance["leg"] == "LF"
    assert SHIPPED.levels_source == "simulated-air-swings"


def test_a_model_without_provenance_still_loads_and_says_where_its_levels_came_from(tmp_path):
    stored = model_store.load_model(DEFAULT_OE_MODEL)
    legacy = tmp_path / "legacy.model"  # the shipped model as it was written before provenance
    model_store.save_model(legacy, kind=stored.kind, arrays=stored.arrays, joints=stored.joints,
                           history=stored.history, leg=stored.leg, data_sha256=stored.data_sha256,
                           training=stored.training, params=stored.params, libraries=stored.libraries)
    assert model_store.load_model(legacy).provenance == {} and model_store.load_model(legacy).levels_source is None
    assert FreeRunModel.load(legacy).levels_source == "simulated-air-swings"  # inferred from its training record


def test_provenance_round_trips_and_an_unknown_source_is_refused(tmp_path):
    model = FreeRunModel(SHIPPED.params, SHIPPED.grav, SHIPPED.calibration, psi_rms=SHIPPED.psi_rms, leg="RM",
                         provenance={"levels_source": "robot-air-swings", "swings": 30})
    model.save(tmp_path / "m.model")
    back = FreeRunModel.load(tmp_path / "m.model")
    assert back.provenance == {"levels_source": "robot-air-swings", "swings": 30}
    assert model_store.load_model(tmp_path / "m.model").levels_source == "robot-air-swings"
    model.provenance = {"levels_source": "guesswork"}
    with pytest.raises(ValueError, match="levels_source 'guesswork'"):
        model.save(tmp_path / "bad.model")
    assert not (tmp_path / "bad.model").exists()


# --- the state machine, on the mirror HAL (no physics: every goal reads back exactly) ----------------


class Lockstep:
    """Supervisor + ControlLoop ticked in lockstep, commands through the real protocol path
    (scarabd.commands validation -> the loop's inbox -> Supervisor.apply at a tick)."""

    def __init__(self, hal, jobs=InlineJobs):
        from scarabd.fault_injection import fault_names
        from scarabd.lifecycle import Supervisor
        from scarabd.loop import ControlLoop
        from scarabd.telemetry import EventQueue

        self.hal = hal
        self.events = EventQueue(maxlen=100_000)
        make = lambda: Controller(ROBOT, EstimatorSlots(make_estimator("recommended", ROBOT)))  # noqa: E731
        self.sup = Supervisor(make, hal.torque, self.events.post, int(0.5e9))
        self.sup.configure()
        self.sup.hal_kind = hal.kind
        self.sup.calibration_jobs = jobs
        self.loop = ControlLoop(hal, self.sup, self.events)
        self.rules = proto.Rules(limits=proto.Limits(1, 1, 1), gaits=("tripod",), modes=("adaptive",),
                                 check_estimator=lambda s: None, fault_injection=True, faults=fault_names())
        self.now = time.monotonic_ns()
        self.seq = 0
        self.seen: list = []
        self.goals: list = []  # (ctl tick, 18 goals written) for the ticks recorded
        self.record = False

    def ticks(self, n: int) -> None:
        for _ in range(n):
            self.now += 10_000_000
            self.loop._tick(self.now, self.now, 10_000_000, time.monotonic_ns)
            if self.record:
                self.goals.append((self.sup.ctl.tick, self.sup.ctl.goals.copy()))
        self.seen += [(name, f) for _, name, f in self.events.drain()]

    def command(self, cmd: str, **args):
        self.seq += 1
        req = proto.parse_request(proto.request("test", self.seq, cmd, **args), self.rules)
        fut = self.loop.submit(req.cmd, dict(req.args), self.now)
        self.ticks(1)
        outcome, value = fut.result()
        if outcome != "ok":
            raise CommandRejected(value)
        return value

    def stand(self) -> None:
        self.command("stand")
        self.ticks(300)
        assert self.sup.ctl.state is RobotState.STANDING

    def until_finished(self, timeout_s: float = 300.0) -> None:
        """Tick until the run ends. While the child plans, the world waits (no tick), so the
        swings start from the same state however long the planning took: deterministic."""
        deadline = time.monotonic() + timeout_s
        cal = self.sup.calibration
        while not cal.finished:
            assert time.monotonic() < deadline, self.sup.calibration_status()
            if cal.phase is Phase.PLANNING and not cal._plan_job.done:
                time.sleep(0.005)
                continue
            self.ticks(1 if cal.phase is Phase.PLANNING else 20)
            if cal.phase is Phase.FITTING:
                time.sleep(0.005)  # the child works; the robot holds

    def calibration_events(self) -> list[dict]:
        return [f for name, f in self.seen if name == "calibration"]


def mirror_run() -> Lockstep:
    from hal.mirror import MirrorHAL

    c = Controller(ROBOT, make_estimator("threshold", ROBOT))
    hal = MirrorHAL(c.sit_joints())
    hal.open()
    r = Lockstep(hal)
    r.stand()
    return r


def test_one_leg_at_a_time_swings_while_the_others_hold_and_every_swing_tick_is_recorded(tmp_path):
    from lab.logio import read_log

    r = mirror_run()
    hold = r.sup.ctl.goals.copy()
    with pytest.raises(CommandRejected, match="not lifted"):  # the mirror feels no weight: never lifted
        r.command("calibrate", legs="LM,RR", swings=MIN_SWINGS, out=str(tmp_path / "c"))
    started = r.command("calibrate", legs="LM,RR", swings=MIN_SWINGS, out=str(tmp_path / "c"), on_stand=True)
    assert started["legs"] == ["LM", "RR"] and started["support"] == "stand"
    with pytest.raises(CommandRejected, match="calibrating"):
        r.command("walk", vx=0.01)
    r.record = True
    r.until_finished()
    cal = r.sup.calibration
    assert cal.phase is Phase.DONE, cal.reason
    goals = np.array([g for _, g in r.goals])
    moved = np.abs(goals - hold).max(axis=0) > 1e-9
    assert moved.reshape(6, 3).any(axis=1).tolist() == [False, True, False, False, False, True]  # LM, RR only
    assert np.array_equal(goals[-1], hold)  # each leg ends exactly at its hold joints
    events = r.calibration_events()
    phases = [e["phase"] for e in events]
    assert phases[:3] == ["started", "planned", "leg"] and phases[-2:] == ["fitting", "done"]
    assert phases.count("swing") == 2 * MIN_SWINGS and phases.count("leg") == 2

    # the log: scarab-log v1, row k = the goal sent in tick k and the position read in tick k
    # (on the mirror: the goal sent in tick k - 1)
    out = tmp_path / "c"
    log = read_log(out / LOG_NAME)
    assert log.legs() == ("LM", "RR") and log.meta["recorded_by"] == "scarabd" and log.meta["support"] == "stand"
    lm = log.select_leg("LM")
    for a, b in lm.segment_bounds():  # one segment per swing
        assert np.array_equal(lm.meas[a + 1 : b], lm.set[a : b - 1])
    assert len(lm.segment_bounds()) == MIN_SWINGS
    summary = json.loads((out / SUMMARY_NAME).read_text())
    assert summary["log_sha256"] == log.sha256() and set(summary["models"]) == {"LM", "RR"}
    assert summary["spec"] is None  # two legs: loaded leg by leg, no whole-robot spec
    for leg in ("LM", "RR"):
        stored = model_store.load_model(out / model_name(leg))
        assert stored.leg == leg and stored.data_sha256 == log.sha256()
        assert stored.provenance["levels_source"] == "robot-air-swings" and stored.provenance["hal"] == "mock"
        assert stored.provenance["swings"] == MIN_SWINGS and stored.provenance["legs"] == ["LM", "RR"]
    # hot-loaded on those legs only
    model = r.sup.ctl.estimator.leg_report()
    assert model["LM"]["model"] == f"oe:{out / 'oe-LM.model'}" and model["RR"]["model"] == f"oe:{out / 'oe-RR.model'}"
    assert model["LF"]["model"] == "oe"
    assert r.sup.calibration_status()["loaded"] == ["LM", "RR"]


def test_the_text_status_has_a_calibration_line_idle_running_done_aborted_failed(tmp_path):
    """`scarabctl status` (text): one `calibrate` line from the run's snapshot, as `--json` has it."""
    from scarabd.ctl_format import format_status

    r = mirror_run()

    def line() -> str:
        lines = [x for x in format_status({"calibration": r.sup.calibration_status()}).splitlines()
                 if x.startswith("calibrate")]
        assert len(lines) == 1, lines
        return lines[0]

    assert line() == "calibrate idle"
    out = tmp_path / "c"
    r.command("calibrate", legs="LM,RR", swings=MIN_SWINGS, out=str(out), on_stand=True)
    while (r.sup.calibration_status().get("leg_swings_done") or 0) < 2:
        r.ticks(1)
    pct = f"{100 * r.sup.calibration_status()['progress']:.0f}"
    assert line() == f"calibrate running  leg LM swing 3/{MIN_SWINGS}  (leg 1 of 2, {pct} % of all swings)  -> {out}"
    r.until_finished()
    assert line() == f"calibrate done  models {out}/oe-LEG.model for LM,RR  loaded on LM,RR"

    r.command("calibrate", legs="LF", swings=MIN_SWINGS, out=str(tmp_path / "a"), on_stand=True)
    r.ticks(150)
    r.command("calibrate_abort")
    assert line() == "calibrate aborting  leg LF back to its hold position (calibrate --abort)"
    r.ticks(200)
    done = r.sup.calibration_status()["swings_done"]
    assert line() == f"calibrate aborted: calibrate --abort ({done} swings done; nothing loaded)"

    failed = {**r.sup.calibration_status(), "phase": "failed", "reason": "fit: ValueError: LF: only 2 of 10 swings"}
    assert format_status({"calibration": failed}).splitlines()[-2] == "calibrate failed: fit: ValueError: LF: only 2 of 10 swings"


def test_the_levels_are_what_the_held_out_swings_of_the_log_give_the_saved_model(tmp_path):
    from lab.logio import read_log

    r = mirror_run()
    r.command("calibrate", legs="RF", swings=MIN_SWINGS, out=str(tmp_path), on_stand=True, load=False)
    r.until_finished()
    assert r.sup.calibration.phase is Phase.DONE and r.sup.calibration.loaded == []
    log = read_log(tmp_path / LOG_NAME)
    model = FreeRunModel.load(tmp_path / model_name("RF"))
    swings = _swings(log, tmp_path / LOG_NAME, "RF")
    _, held = split_swings(len(swings))
    res, dirs = descent_residuals(model, [swings[i] for i in held], LEVER)
    again = calibrate(res, dirs)
    for name in ("drift", "cusum_h", "r_max"):
        assert np.array_equal(getattr(again, name), getattr(model.calibration, name)), name


def _swings(log, path, leg: str) -> list:
    """The swings of one leg of a daemon log, with the gait's descents from its `descending` column."""
    from lab.cli.calibrate import descending_column

    desc = descending_column(str(path), len(log))
    part = log.select_leg(leg)
    d = desc[log.leg == leg]
    out = []
    for a, b in part.segment_bounds():
        first = a + int(np.argmax(d[a:b]))
        out.append(RecordedSwing(part.set[a:b], part.meas[a:b], first - a))
    return out


def test_a_swing_with_a_reading_that_was_not_fresh_is_left_out_of_the_fit(tmp_path):
    """A reply lost on the bus (the sample's age > 0 for the moving leg) marks its row `stale`
    in the log, and the fit leaves that swing out."""
    from hal.interface import JointSample
    from lab.logio import read_log
    from lab.cli.calibrate import flag_column

    r = mirror_run()
    read = r.hal.read

    def reading():  # RF's reading of one tick of its second swing is last tick's (age 1)
        s = read()
        cal = r.sup.calibration
        if cal is not None and cal.phase is Phase.SWINGING:
            prog = cal.programs[0]
            if prog.row[cal.cursor] == prog.bounds[1][0] + 5:  # the row this tick records
                age = np.zeros(18, dtype=np.int32)
                age[9:12] = 1
                return JointSample(s.t, s.position, age, age == 0)
        return s

    r.hal.read = reading
    r.command("calibrate", legs="RF", swings=MIN_SWINGS, out=str(tmp_path), on_stand=True, load=False)
    r.until_finished()
    assert r.sup.calibration.phase is Phase.DONE, r.sup.calibration.reason
    log = read_log(tmp_path / LOG_NAME)
    stale = flag_column(str(tmp_path / LOG_NAME), len(log), "stale")
    assert stale.sum() == 1
    (a, b) = log.segment_bounds()[1]
    assert stale[a:b].any()
    model = FreeRunModel.load(tmp_path / model_name("RF"))
    assert model.meta["stale_swings"] == 1 and model.meta["fit_swings"] + model.meta["held_out_swings"] == MIN_SWINGS - 1


def test_an_abort_brings_the_leg_back_to_its_hold_and_stop_does_the_same(tmp_path):
    for how in ("calibrate_abort", "stop"):
        r = mirror_run()
        hold = r.sup.ctl.goals.copy()
        r.command("calibrate", legs="LF", swings=MIN_SWINGS, out=str(tmp_path / how), on_stand=True)
        r.ticks(150)  # mid-swing
        assert r.sup.ctl.steppers[0].state in (LegState.SWING_UP, LegState.SWING_DOWN)
        assert np.abs(r.sup.ctl.goals - hold).max() > 0.01
        r.command(how)
        assert r.sup.calibration.phase is Phase.RETURNING
        r.ticks(200)
        assert r.sup.calibration.phase is Phase.ABORTED and r.sup.calibration.reason in ("calibrate --abort", "stop")
        assert np.allclose(r.sup.ctl.goals, hold) and r.sup.ctl.steppers[0].state is LegState.STANCE
        assert not (tmp_path / how / LOG_NAME).exists()  # nothing written for an aborted run
        r.command("walk", vx=0.01)  # and the robot may walk again
    with pytest.raises(CommandRejected, match="no calibration is running"):
        r.command("calibrate_abort")


def test_sitting_down_mid_swing_aborts_at_once_and_the_sit_starts_where_the_leg_is(tmp_path):
    r = mirror_run()
    r.command("calibrate", legs="LF", swings=MIN_SWINGS, out=str(tmp_path), on_stand=True)
    r.ticks(150)
    before = r.sup.ctl.goals.copy()
    r.command("sit")
    assert r.sup.calibration.phase is Phase.ABORTED and "lifecycle stopping" in r.sup.calibration.reason
    # the sit's feet move starts from the leg's goals where the abort left them: no jump
    assert np.abs(r.sup.ctl.goals[:3] - before[:3]).max() < 0.02
    r.ticks(400)
    assert r.sup.state.value == "inactive"


def test_a_safety_action_aborts_a_moving_calibration(tmp_path):
    from scarabd.safety import SafetyAction

    r = mirror_run()
    r.command("calibrate", legs="LF", swings=MIN_SWINGS, out=str(tmp_path), on_stand=True)
    r.ticks(120)
    r.sup._act([SafetyAction("reduce_torque", {"joint": "LF.femur", "reason": "temperature"}, joint=1)])
    assert r.sup.calibration.phase is Phase.ABORTED and r.sup.calibration.reason == "safety: reduce_torque"


def _policy_and_niceness(_):
    import os

    return os.sched_getscheduler(0), os.nice(0)


def test_the_jobs_run_as_ordinary_niced_work_though_the_real_time_control_thread_starts_them():
    """A thread inherits its creator's SCHED_FIFO, and a child forked from it too: at the
    control thread's priority the planning child held the loop off its deadline."""
    import os
    import threading

    seen = {}

    def control():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (AttributeError, OSError):
            seen["skip"] = True
            return
        jobs = ProcessJobs()
        job = jobs.run(_policy_and_niceness, None, then=lambda child: (child, os.sched_getscheduler(0)))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # wait as an ordinary thread
        deadline = time.monotonic() + 60
        while not job.done and time.monotonic() < deadline:
            time.sleep(0.02)
        jobs.close()
        seen["job"] = job

    t = threading.Thread(target=control)
    t.start()
    t.join()
    if seen.get("skip"):
        pytest.skip("SCHED_FIFO not allowed here")
    job = seen["job"]
    assert job.done and job.error is None, job.error
    (policy, nice), helper = job.result  # the child's, and the helper thread's that spawned it
    assert policy == os.SCHED_OTHER and nice >= 10 and helper == os.SCHED_OTHER


def test_the_fit_on_the_robot_imports_no_lab_scipy_or_physics(tmp_path):
    """Plan, record (the mirror's reading back) and fit in a fresh interpreter, as the daemon's
    child does, then look at what got imported."""
    probe = (
        "import sys, numpy as np\n"
        "from gait.robot import load_robot\n"
        "from gait.controller import Controller\n"
        "from estimator.threshold import ThresholdEstimator\n"
        "from scarabd.calibration import CalibrationRequest, plan_job, fit_job\n"
        "robot = load_robot()\n"
        "c = Controller(robot, ThresholdEstimator())\n"
        "hold = c.stand_feet()\n"
        "hold = np.concatenate([c.kin[k].ik_nearest_body(hold[k]) for k in range(6)])\n"
        f"req = CalibrationRequest((0,), 10, {str(tmp_path)!r}, True, False, 'stand', 'today', 'mock')\n"
        "(prog,) = plan_job(robot, req, hold)\n"
        "last = hold[:3]\n"
        "for i in range(prog.ticks):\n"
        "    r = prog.row[i]\n"
        "    if r >= 0:\n"
        "        prog.t[r], prog.set[r], prog.meas[r] = 0.01 * i, prog.goals[i], last\n"
        "    last = prog.goals[i]\n"
        "fit_job(req, [prog], (robot.femur.length, robot.tibia.length), "
        f"{str(DEFAULT_OE_MODEL)!r})\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('mujoco', 'matplotlib', 'sklearn', 'scipy', 'lab') or m.startswith('hal.emulator'))\n"
        "print(' '.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == []
    assert (tmp_path / "oe-LF.model").is_file() and (tmp_path / LOG_NAME).is_file()


# --- the emulated robot, in lockstep ------------------------------------------------------------------


def world_run(effects=()) -> Lockstep:
    """The emulator world behind the daemon's real-time HAL (in this process, stepped by the
    loop's tick), with the planning and the fit in a spawned child as in the daemon. Each
    measured sample the HAL reads is kept, to compare the log with."""
    from hal.emulator.lockstep_hal import WorldLockstepHAL
    from hal.emulator.realtime_hal import WorldRealtimeHAL
    from hal.emulator.world import World

    world = World(ROBOT, effects=effects)
    c = Controller(ROBOT, make_estimator("threshold", ROBOT))
    world.reset(c.sit_joints(), body_height=ROBOT.gait.sit_height + ROBOT.foot_radius + 0.002)
    hal = WorldRealtimeHAL(WorldLockstepHAL(world))
    hal.open()
    r = Lockstep(hal, jobs=ProcessJobs)
    r.read = []
    read = hal.read

    def reading():
        sample = read()
        r.read.append(sample.position.copy())
        return sample

    hal.read = reading
    return r


def lift_and_calibrate(r: Lockstep, out: Path, **args) -> None:
    from scarabd.fault_injection import FaultContext, apply_fault

    r.stand()
    with pytest.raises(CommandRejected, match="not lifted"):
        r.command("calibrate", out=str(out), **args)
    apply_fault(FaultContext(r.hal, r.sup, r.loop), {"fault": "lift", "target": "all", "value": 0.1})
    r.ticks(100)
    assert [f["action"] for n, f in r.seen if n == "safety"] == ["lifted"]
    r.command("calibrate", out=str(out), **args)
    r.until_finished()
    assert r.sup.calibration.phase is Phase.DONE, r.sup.calibration.reason
    assert not r.hal.world.contacts().any()  # nothing touched anything: swings in the air


@needs_world
@pytest.mark.slow
def test_the_lift_drill_then_calibrate_all_legs_then_the_model_walks_rough_ground(tmp_path):
    """The issue's must-show, in lockstep: lifted by the drill, `calibrate` through the command
    path, the log and six models written (the robot's provenance, levels unlike the shipped
    model's, the log's rows the robot's own measurements), hot-loaded; set down, standing; the
    calibrated model walks 2 m of rough ground (5 m measured in docs/design/calibration.md)
    with every touchdown detected within 3 ticks."""
    from lab.lockstep_walk import WalkConfig, run_walk
    from lab.logio import read_log
    from scarabd.fault_injection import FaultContext, apply_fault

    out = tmp_path / "cal"
    r = world_run()
    lift_and_calibrate(r, out, swings=MIN_SWINGS)
    log = read_log(out / LOG_NAME)
    assert log.legs() == LEG_NAMES and log.meta["support"] == "lifted" and log.meta["hal"] == "emulator"
    from lab.cli.calibrate import flag_column

    assert not flag_column(str(out / LOG_NAME), len(log), "stale").any()  # every reading fresh
    read = np.array(r.read)
    for leg in LEG_NAMES:
        k = LEG_NAMES.index(leg)
        part = log.select_leg(leg)
        robot_q = {tuple(q) for q in read[:, 3 * k : 3 * k + 3]}
        assert all(tuple(q) in robot_q for q in part.meas), leg  # the robot's own readings
        model = FreeRunModel.load(out / model_name(leg))
        assert model.provenance["levels_source"] == "robot-air-swings" and model.levels_source == "robot-air-swings"
        assert model.leg == leg and model_store.load_model(out / model_name(leg)).data_sha256 == log.sha256()
        assert not np.array_equal(model.calibration.r_max, SHIPPED.calibration.r_max)
        assert not np.array_equal(model.calibration.drift, SHIPPED.calibration.drift)
        # the levels are those of the log's held-out swings under the saved model
        swings = _swings(log, out / LOG_NAME, leg)
        _, held = split_swings(len(swings))
        again = calibrate(*descent_residuals(model, [swings[i] for i in held], LEVER))
        assert np.array_equal(again.r_max, model.calibration.r_max) and np.array_equal(again.drift, model.calibration.drift)
    report = r.sup.ctl.estimator.leg_report()
    assert all(report[leg]["model"] == f"oe:{out / model_name(leg)}" for leg in LEG_NAMES)
    status = r.sup.calibration_status()
    assert status["loaded"] == list(LEG_NAMES) and status["result"]["spec"].startswith("oe:")

    apply_fault(FaultContext(r.hal, r.sup, r.loop), {"fault": "lift", "target": "all", "value": 0.0})
    r.ticks(400)
    assert [f["action"] for n, f in r.seen if n == "safety"] == ["lifted", "landed"]
    assert r.sup.ctl.state is RobotState.STANDING

    spec = status["result"]["spec"]
    walk = run_walk(WalkConfig(terrain="rough", distance=2.0, seed=1), ROBOT, make_estimator(spec, ROBOT))
    td = walk["touchdowns"]
    assert walk["reached"] and not walk["fell"], walk["fall"]
    # every touchdown within 3 ticks; early stops within the contact benchmark's bar, <= 1 per 100
    # swings (docs/design/ax12-calibration.md, "The switch", says what the one in 204 is)
    assert td["touchdowns"] >= 80 and td["recall"] == 1.0 and td["premature_per_100_swings"] <= 1.0, td


@needs_world
def test_a_leg_with_a_rubber_band_is_calibrated_on_its_own_motion_not_on_our_worlds(tmp_path):
    """LF's tibia pulled by a rubber band (0.2 N*m/rad, the seed's rubber(t)): the shipped
    model is far off this leg, and so would be levels set on our unmodified world's block
    swings; the calibration fits the leg's recorded motion and sets its levels there. (A band
    on the femur: the next test.)"""
    from hal.emulator.effects import parse_effect
    from lab.logio import read_log
    from lab.training.air_calibration import collect_air_swings, swing_descents

    out = tmp_path / "band"
    r = world_run(effects=(parse_effect("spring:LF.tibia:0.2,-1.0"),))
    lift_and_calibrate(r, out, legs="LF", swings=MIN_SWINGS)
    log = read_log(out / LOG_NAME)
    model = FreeRunModel.load(out / model_name("LF"))
    swings = _swings(log, out / LOG_NAME, "LF")
    _, held = split_swings(len(swings))
    mine = [swings[i] for i in held]
    rms = lambda m, sw: np.sqrt(np.mean(np.concatenate(descent_residuals(m, sw, LEVER)[0]) ** 2, axis=0))  # noqa: E731
    assert rms(SHIPPED, mine)[2] > 0.012  # the band: the shipped tibia is 12+ mrad off on the robot's swings
    assert rms(model, mine)[2] < 0.005  # the calibrated one fits them
    again = calibrate(*descent_residuals(model, mine, LEVER))
    assert np.array_equal(again.r_max, model.calibration.r_max) and np.array_equal(again.drift, model.calibration.drift)
    # The same levels taken on our world's swings (unmodified, on its block) would be others: the
    # calibrated model leans on the band, and our world has none.
    sim = collect_air_swings(ROBOT, "LF", MIN_SWINGS, seed=0)
    sim_swings = [RecordedSwing(sim.set[a:b], sim.meas[a:b], d - a) for a, d, b in swing_descents(sim, ROBOT, "LF")]
    from_sim = calibrate(*descent_residuals(model, [sim_swings[i] for i in held], LEVER))
    assert from_sim.r_max[2] > 2 * model.calibration.r_max[2], (from_sim.r_max, model.calibration.r_max)


@needs_world
def test_a_leg_with_a_rubber_band_on_its_femur_is_lifted_not_flipped_and_is_calibrated(tmp_path):
    """The seed's rubber(f) on LF: hanging, the band bends that femur down as the ground
    pressing its knee would, and the lifted robot's support went past the flipped threshold:
    the trunk watch called it upside down and `calibrate` was refused. One leg pulled is not the
    ground (scarabd.trunk_state.PRESSED_LEGS): it reads lifted, and LF is calibrated."""
    from hal.emulator.effects import parse_effect

    out = tmp_path / "femur-band"
    r = world_run(effects=(parse_effect("spring:LF.femur:0.2,-1.0"),))
    lift_and_calibrate(r, out, legs="LF", swings=MIN_SWINGS)  # lifted, not flipped; done
    assert r.sup.safety_state()["trunk"] == "lifted"
    model = FreeRunModel.load(out / model_name("LF"))
    assert model.levels_source == "robot-air-swings" and r.sup.calibration_status()["loaded"] == ["LF"]


# --- the daemon, through scarabctl --------------------------------------------------------------------


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.returncode != 0 and len(lines) == 1 and "Traceback" not in lines[0], result.stderr
    return lines[0]


@needs_world
@pytest.mark.slow
def test_scarabctl_calibrate_on_the_emulated_robot_end_to_end(start_daemon, subscribe, tmp_path):
    d = start_daemon("--fault-injection")
    events = subscribe(d.telemetry, ("event",))
    out = tmp_path / "cal"
    assert d.ctl("calibrate", "--swings", "5").returncode == 2  # a usage error: below the range
    d.stand()
    refused = one_line(d.ctl("calibrate", "--legs", "LF", "--out", str(out)))
    assert "not lifted" in refused and "--on-stand" in refused
    d.call("inject", fault="lift", value=0.1)
    messages_until(events, is_safety("lifted"), timeout=15.0)
    run = d.ctl("calibrate", "--legs", "LF", "--swings", str(MIN_SWINGS), "--out", str(out), "--wait", timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "calibrate: started  LF, 10 swings each, lifted" in run.stdout
    assert "LF: swing 10/10" in run.stdout and "calibrate: done" in run.stdout and "loaded" in run.stdout
    status = d.status()
    cal = status["calibration"]
    assert cal["phase"] == "done" and cal["loaded"] == ["LF"] and cal["leg_seconds"]["LF"] > 15  # real time
    assert status["estimator"]["model"]["LF"] == f"oe:{out / 'oe-LF.model'}"
    assert status["estimator"]["model"]["RM"] == "oe"  # the daemon's default, `recommended`
    assert FreeRunModel.load(out / "oe-LF.model").levels_source == "robot-air-swings"
    assert (out / LOG_NAME).is_file() and (out / SUMMARY_NAME).is_file()
    d.call("inject", fault="lift", value=0.0)
    d.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing again")
