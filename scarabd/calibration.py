"""`calibrate`: the robot, lifted or on its stand, swings each leg in the air with the gait's own
swings while it records; the oe model is calibrated on that motion and loaded.

One leg at a time (the others hold) runs N swings of `gait.air_swings` (the walking controller's
own swing plans, each from rest, with unrecorded return moves between them), and every tick of a
swing is recorded: the goal sent and the position read (scarab-log v1 rows), with the gait's
`descending` flag. Then, off the control thread, the shipped `recommended` model is adapted to
each leg's recorded swings with the robot half's numpy fitting (`estimator.oe.calibrate_on_swings`:
the online adaptation's replay, bounds and acceptance rule), its decision levels set on the
held-out swings' descents, and the log, one model per leg (provenance `robot-air-swings`) and a
summary are written to the output directory; the models are then hot-loaded, leg by leg.

`CalibrationRun` is the state machine the control thread steps once a tick (O(1), no allocation:
the programs and the record are arrays made by the planning job); planning and the fit run in a
spawned child process (`ProcessJobs`), never on the control thread. The Supervisor
(scarabd.lifecycle) owns the run: it refuses what cannot start (`refusal`), aborts it on any
safety action or when the robot leaves its hold, and installs the models.

Why, the preconditions and measured numbers: docs/design/calibration.md.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Callable

import numpy as np

from gait.air_swings import RETURN_STEP, plan_air_swings
from gait.kinematics import robot_kinematics
from gait.leg_stepper import LegState
from gait.modes import RobotState
from gait.robot import JOINT_NAMES, LEG_NAMES
from gait.trajectory import interpolate_by_step
from hal import files
from scarabd.commands import CALIBRATE_SWINGS, CALIBRATE_SWINGS_RANGE

SCHEMA = "scarab-calibration/1"
# Swings per leg (the protocol's, scarabd.commands): 30 = 20 fitted + 10 held out (~690 descent
# samples for the levels), ~63 s a leg; 10 leaves 3 held out, ~200 descent samples (what a leg's
# own levels rest on online, freerun_adapt.LEVEL_SAMPLES); 200 takes ~7 min a leg.
DEFAULT_SWINGS = CALIBRATE_SWINGS
MIN_SWINGS, MAX_SWINGS = CALIBRATE_SWINGS_RANGE
LOG_NAME = "air-swings.csv"
SUMMARY_NAME = "calibration.json"
DT = 0.01
HOME_REST_TICKS = 20  # at the hold position between legs, before the next leg starts
CHILD_NICE = 10  # the planning and fitting child's niceness
LEVELS_SOURCE = "robot-air-swings"
# the scarab-log v1 columns, then two extras (readers ignore unknown columns): `descending`, the
# gait checks for contact on that row; `stale`, a joint of the leg was not read afresh that tick
LOG_COLUMNS = ("t", "leg", *(f"set_{j}" for j in JOINT_NAMES), *(f"meas_{j}" for j in JOINT_NAMES),
               "descending", "stale")


class Phase(str, Enum):
    PLANNING = "planning"  # the child plans the swings; the robot holds
    SWINGING = "swinging"  # a leg runs its program (return moves, swings)
    RETURNING = "returning"  # aborted by the operator: the leg goes back to its hold position
    FITTING = "fitting"  # the swings are done; the child fits and writes the files
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"


MOVING = (Phase.PLANNING, Phase.SWINGING, Phase.RETURNING)  # the run holds the robot
TERMINAL = (Phase.DONE, Phase.ABORTED, Phase.FAILED)
_HOLDS = (RobotState.HOLDING, RobotState.STANDING)


# --- where the results go ---------------------------------------------------------------------


def state_dir(env=None) -> Path:
    """The daemon's state folder: systemd's StateDirectory= ($STATE_DIRECTORY, /var/lib/scarabd
    for the service), else $XDG_STATE_HOME/scarabd, else ~/.local/state/scarabd."""
    env = os.environ if env is None else env
    if env.get("STATE_DIRECTORY"):
        return Path(env["STATE_DIRECTORY"].split(":")[0])
    if env.get("XDG_STATE_HOME"):
        return Path(env["XDG_STATE_HOME"]) / "scarabd"
    return Path(env.get("HOME") or Path.home()) / ".local" / "state" / "scarabd"


def default_out_dir(when: float, env=None) -> Path:
    """<state dir>/calibration/<UTC date and time>: one folder per calibration."""
    return state_dir(env) / "calibration" / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(when))


def model_name(leg: str) -> str:
    return f"oe-{leg}.model"


def check_out_dir(text: str) -> str | None:
    """Why `text` cannot be a calibration's output folder, or None. Off the control thread."""
    path = Path(text)
    if not path.is_absolute():
        return f"{text}: give the output folder as an absolute path (the daemon's working directory is not yours)"
    if path.exists() and not path.is_dir():
        return f"{text}: exists and is not a folder"
    if (path / LOG_NAME).exists():
        return f"{text}: already holds a calibration ({LOG_NAME}); give another folder"
    return None


# --- the request and its preconditions --------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationRequest:
    legs: tuple[int, ...]
    swings: int
    out_dir: str
    on_stand: bool  # the operator says the legs swing free (a stand, a block): `lifted` not required
    load: bool  # hot-load the models when done
    support: str  # "lifted" (the trunk watch) or "stand" (the operator's word)
    date: str  # UTC, ISO 8601
    hal: str  # the HAL kind: emulator, dynamixel, mock
    seed: int = 0  # the swings of leg k are planned with seed + k

    @property
    def leg_names(self) -> list[str]:
        return [LEG_NAMES[k] for k in self.legs]


def refusal(*, lifecycle: str, torque: bool, robot_state: RobotState, trunk: str, on_stand: bool,
            legs, disabled_leg: int | None, lost_joints=(), running: bool = False) -> str | None:
    """Why a calibration cannot start now, as one line, or None. Pure."""
    if running:
        return "a calibration is already running (scarabctl calibrate --abort ends it)"
    if lifecycle != "active" or not torque:
        return (f"calibrate needs torque on and the robot up (the daemon is {lifecycle}): stand it up first, then "
                "lift it so its legs swing free (or put it on its stand and give --on-stand)")
    if robot_state is RobotState.WALKING:
        return "the robot is walking: stop it first (calibrate swings its legs in the air, it never walks)"
    if robot_state not in _HOLDS:
        return f"the robot is {robot_state.value}: wait until it stands or holds"
    if trunk in ("flipped", "on_belly", "tilted"):
        what = {"flipped": "upside down", "on_belly": "on its belly", "tilted": "tilted"}[trunk]
        return f"the robot is {what}: its legs cannot swing free; set it right, then lift it"
    if trunk != "lifted" and not on_stand:
        return ("the robot is not lifted: its feet carry it (trunk upright). Lift it so its legs swing free "
                "in the air, or, on a stand or a block, say so with --on-stand")
    if disabled_leg is not None and disabled_leg in legs:
        return f"{LEG_NAMES[disabled_leg]} is out of the gait (a servo failed): it cannot be calibrated"
    lost = sorted(j for j in lost_joints if j // 3 in legs)
    if lost:
        names = ", ".join(f"{LEG_NAMES[j // 3]}.{JOINT_NAMES[j % 3]}" for j in lost)
        return f"servo {names} lost: not calibrating its leg until it answers again"
    return None


# --- the plan (made in the child process) -------------------------------------------------------------


@dataclass
class LegProgram:
    """One leg's calibration, tick by tick: the goal to send, the record row it fills (-1: an
    unrecorded return move or rest), whether the gait would check for contact there; and the
    record itself, filled on the control thread."""

    leg: int
    goals: np.ndarray  # (P, 3) rad
    row: np.ndarray  # (P,) int64
    descending: np.ndarray  # (P,) bool
    swing_end: np.ndarray  # (P,) bool: the last recorded tick of a swing
    swings: int
    t: np.ndarray = field(repr=False)  # (R,) s
    set: np.ndarray = field(repr=False)  # (R, 3)
    meas: np.ndarray = field(repr=False)  # (R, 3)
    bounds: list = field(repr=False)  # [(start row, first descending row, stop row)] per swing
    stale: np.ndarray = field(repr=False, default=None)  # (R,) bool: a joint's reading was not fresh

    def __post_init__(self):
        if self.stale is None:
            self.stale = np.zeros(len(self.t), dtype=bool)

    @property
    def ticks(self) -> int:
        return len(self.goals)


def _return_path(kin, start_leg, end_leg) -> np.ndarray:
    """Joint goals of a slow straight foot move (RETURN_STEP a tick, as between air swings)."""
    pts = interpolate_by_step(np.stack([start_leg, end_leg]), RETURN_STEP)
    return np.array([kin.ik_nearest(p) for p in pts])


def plan_leg(robot, leg: int, swings: int, seed: int, hold_q) -> LegProgram:
    """The gait's own air swings for `leg` (`plan_air_swings`), from the leg's hold position and
    back to it, exactly: the last goals are its hold joints."""
    kin = robot_kinematics(robot)[leg]
    hold_q = np.asarray(hold_q, dtype=float)
    hold_foot = kin.fk(hold_q)
    plan = plan_air_swings(robot, LEG_NAMES[leg], swings, seed)
    first_start = plan[0][0][0]  # the first return move starts at the neutral stance foot
    parts: list[tuple[np.ndarray, bool, np.ndarray | None]] = []  # (goals, recorded, descending)
    parts.append((_return_path(kin, hold_foot, first_start), False, None))
    for move, swing in plan:
        parts.append((np.array([kin.ik_nearest(p) for p in move]), False, None))
        parts.append((np.array([kin.ik_nearest(p) for p in swing.path]), True, np.asarray(swing.descending, bool)))
    last = plan[-1][1].path[-1]
    parts.append((_return_path(kin, last, hold_foot), False, None))
    parts.append((np.repeat(hold_q[None], HOME_REST_TICKS, axis=0), False, None))
    goals, rows, desc, ends, bounds = [], [], [], [], []
    r = 0
    for q, recorded, d in parts:
        goals.append(q)
        n = len(q)
        if recorded:
            rows.append(np.arange(r, r + n))
            desc.append(d)
            end = np.zeros(n, bool)
            end[-1] = True
            ends.append(end)
            first = int(np.argmax(d)) if d.any() else n
            bounds.append((r, r + first, r + n))
            r += n
        else:
            rows.append(np.full(n, -1))
            desc.append(np.zeros(n, bool))
            ends.append(np.zeros(n, bool))
    return LegProgram(leg, np.concatenate(goals), np.concatenate(rows).astype(np.int64), np.concatenate(desc),
                      np.concatenate(ends), swings, np.zeros(r), np.zeros((r, 3)), np.zeros((r, 3)), bounds)


def plan_job(robot, request: CalibrationRequest, hold_goals) -> list[LegProgram]:
    """In the child: make the output folder and plan every leg."""
    out = Path(request.out_dir)
    problem = check_out_dir(str(out))
    if problem is not None:
        raise ValueError(problem)
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise ValueError(f"{out}: not writable by the daemon")
    hold_goals = np.asarray(hold_goals, dtype=float)
    return [plan_leg(robot, k, request.swings, request.seed + k, hold_goals[3 * k : 3 * k + 3])
            for k in request.legs]


# --- off the control thread: jobs in a spawned child -------------------------------------------------


class Job:
    """A job's outcome, set by its helper thread: `done` last, after `result` or `error`."""

    def __init__(self):
        self.result: Any = None
        self.error: str | None = None
        self.done = False


def ordinary_scheduling() -> None:
    """This thread back to SCHED_OTHER. A thread the SCHED_FIFO control thread starts inherits
    its policy, and so do the threads and processes it starts in turn: a child planning or
    fitting at the control thread's own real-time priority held it off its deadline (measured:
    a tick 100-110 ms late at each plan's start, 3 of 3, and 330 ms during a six-leg fit)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux, or not allowed: nothing to undo then
        pass


def _child_init() -> None:
    ordinary_scheduling()
    os.nice(CHILD_NICE)


class ProcessJobs:
    """One spawned child process for a run's jobs (planning, then the fit), each submitted and
    awaited by a helper thread, so that neither the spawn nor the pickling falls into a tick.
    `then(result)` runs in that helper thread too (building the estimators to load). The helper
    thread drops the real-time policy it inherits from the control thread before anything else,
    so the child and the pool's own threads run as ordinary, niced work."""

    def __init__(self):
        self._pool = None
        self._lock = threading.Lock()

    def run(self, fn: Callable, *args, then: Callable | None = None) -> Job:
        job = Job()
        threading.Thread(target=self._work, args=(job, fn, args, then), name="scarabd-calibrate", daemon=True).start()
        return job

    def _executor(self):
        with self._lock:
            if self._pool is None:
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor

                # spawn: never fork a threaded daemon (as estimator.adaptation_worker); niced, so
                # the fit yields the CPU to the control loop (and an emulator's world process)
                self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_child_init)
            return self._pool

    def _work(self, job: Job, fn, args, then) -> None:
        ordinary_scheduling()
        try:
            result = self._executor().submit(fn, *args).result()
            job.result = then(result) if then is not None else result
        except BaseException as exc:  # the run reports it; the daemon goes on
            job.error = f"{type(exc).__name__}: {exc}"
        finally:
            job.done = True

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            threading.Thread(target=pool.shutdown, kwargs={"wait": True, "cancel_futures": True},
                             name="scarabd-calibrate-close", daemon=True).start()


class InlineJobs:
    """Jobs run at once in the caller's thread: the pure tests of the state machine."""

    def run(self, fn: Callable, *args, then: Callable | None = None) -> Job:
        job = Job()
        try:
            result = fn(*args)
            job.result = then(result) if then is not None else result
        except Exception as exc:
            job.error = f"{type(exc).__name__}: {exc}"
        job.done = True
        return job

    def close(self) -> None:
        pass


# --- the state machine (control thread) -----------------------------------------------------------


class CalibrationRun:
    """One calibration, stepped by the Supervisor once a tick (`step`). Writes the moving leg's
    three goals into the controller's goals (the other legs keep theirs: they hold) and marks
    it swinging, so telemetry shows the goals really sent, the trunk watch leaves it out of the
    legs on the ground and a bus schedule reads it every tick."""

    def __init__(self, request: CalibrationRequest, robot, hold_goals, jobs, emit: Callable[..., None], *,
                 policy=None, build: Callable[[str], Any] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns):
        """jobs: ProcessJobs (the daemon) or InlineJobs; policy: the guard policy the loaded
        models run under; build(spec) -> the estimator of a model file (default: the daemon's
        `scarabd.config.build_estimator`, adaptation offloaded), called off the control thread."""
        self.request = request
        self.robot = robot
        self.kin = robot_kinematics(robot)
        self.hold_goals = np.array(hold_goals, dtype=float)
        self.jobs = jobs
        self._emit = emit
        self._policy = policy
        self._build = build
        self._clock = clock
        self.phase = Phase.PLANNING
        self.programs: list[LegProgram] = []
        self.leg_index = 0  # into request.legs
        self.cursor = 0  # into the current program
        self.tick = 0  # ticks since the swings began (the log's time axis)
        self.swings_done = 0  # of the current leg
        self.total_done = 0
        self.reason: str | None = None  # why it aborted or failed
        self.result: dict | None = None  # the fit's summary, once done
        self.loaded: list[str] = []
        self.started_ns = clock()
        self.leg_seconds: dict[str, float] = {}
        self._leg_started_ns = 0
        self._home: tuple | None = None  # RETURNING: (leg, foot now, hold foot, steps left)
        self._fit_job: Job | None = None
        self._snap: tuple | None = None
        self._version = 0
        self._plan_job = jobs.run(plan_job, robot, request, self.hold_goals)
        self._event("started", legs=request.leg_names, swings=request.swings, out=request.out_dir,
                    support=request.support, load=request.load)

    # --- introspection -------------------------------------------------------------------------
    @property
    def moving(self) -> bool:
        """The run holds the robot (planning, swinging, returning a leg home)."""
        return self.phase in MOVING

    @property
    def finished(self) -> bool:
        return self.phase in TERMINAL

    @property
    def moving_leg(self) -> int | None:
        if self.phase is Phase.SWINGING:
            return self.programs[self.leg_index].leg
        if self.phase is Phase.RETURNING and self._home is not None:
            return self._home[0]
        return None

    def progress(self) -> float:
        total = len(self.request.legs) * self.request.swings
        return self.total_done / total if total else 1.0

    def snapshot(self) -> dict:
        """Plain data for `status`; rebuilt only when something changed."""
        if self._snap is None or self._snap[0] != self._version:
            leg = self.moving_leg
            self._snap = (self._version, {
                "phase": self.phase.value, "legs": self.request.leg_names, "swings": self.request.swings,
                "leg": None if leg is None else LEG_NAMES[leg], "leg_swings_done": self.swings_done,
                "swings_done": self.total_done, "progress": round(self.progress(), 4),
                "out": self.request.out_dir, "support": self.request.support, "date": self.request.date,
                "estimated_s": self.estimated_s(), "leg_seconds": dict(self.leg_seconds),
                "reason": self.reason, "loaded": list(self.loaded), "result": self.result})
        return self._snap[1]

    def estimated_s(self) -> float | None:
        if not self.programs:
            return None
        return round(sum(p.ticks for p in self.programs) * DT, 1)

    def _changed(self) -> None:
        self._version += 1

    def _event(self, phase: str, **fields) -> None:
        self._changed()
        self._emit("calibration", phase=phase, **fields)

    # --- the tick --------------------------------------------------------------------------------
    def step(self, ctl, measured, may_move: bool, age=None) -> None:
        """Once a tick, after the controller's step. may_move: active, torque on, the controller
        holding or standing (the Supervisor's judgement); without it a moving run aborts.
        age: the tick's JointSample.age (None: every reading fresh)."""
        phase = self.phase
        if phase in MOVING and not may_move:
            self.abort(ctl, f"the robot left its hold ({ctl.state.value})")
            return
        if phase is Phase.SWINGING:
            self._swing_tick(ctl, measured, age)
        elif phase is Phase.PLANNING:
            job = self._plan_job
            if job.done:
                self._planned(ctl, job)
        elif phase is Phase.RETURNING:
            self._return_tick(ctl)
        elif phase is Phase.FITTING:
            job = self._fit_job
            if job is not None and job.done:
                self._fitted(ctl, job)

    def _planned(self, ctl, job: Job) -> None:
        if job.error is not None:
            self._fail(f"planning: {job.error}")
            return
        self.programs = job.result
        self.phase = Phase.SWINGING
        self._event("planned", ticks=sum(p.ticks for p in self.programs), estimated_s=self.estimated_s())
        self._begin_leg(ctl)

    def _begin_leg(self, ctl) -> None:
        prog = self.programs[self.leg_index]
        self.cursor, self.swings_done = 0, 0
        self._leg_started_ns = self._clock()
        ctl.steppers[prog.leg].state = LegState.SWING_UP
        self._event("leg", leg=LEG_NAMES[prog.leg], index=self.leg_index, of=len(self.programs), swings=prog.swings)

    def _swing_tick(self, ctl, measured, age) -> None:
        prog = self.programs[self.leg_index]
        i = self.cursor
        k = prog.leg
        j = slice(3 * k, 3 * k + 3)
        goal = prog.goals[i]
        row = prog.row[i]
        if row >= 0:
            # scarab-log v1: the goal sent in this tick and the position read in this tick, before it acts
            prog.t[row] = self.tick * DT
            prog.set[row] = goal
            prog.meas[row] = measured[j]
            if age is not None and (age[3 * k] or age[3 * k + 1] or age[3 * k + 2]):
                prog.stale[row] = True  # no new reply this tick: the swing is left out of the fit
        ctl.goals[j] = goal
        ctl.steppers[k].state = LegState.SWING_DOWN if prog.descending[i] else LegState.SWING_UP
        self.tick += 1
        self.cursor = i + 1
        if prog.swing_end[i]:
            self.swings_done += 1
            self.total_done += 1
            self._event("swing", leg=LEG_NAMES[k], swing=self.swings_done, of=prog.swings,
                        progress=round(self.progress(), 4))
        if self.cursor == prog.ticks:  # back at its hold joints
            self._end_leg(ctl, prog)

    def _end_leg(self, ctl, prog: LegProgram) -> None:
        ctl.steppers[prog.leg].state = LegState.STANCE
        seconds = (self._clock() - self._leg_started_ns) / 1e9
        self.leg_seconds[LEG_NAMES[prog.leg]] = round(seconds, 2)
        self.leg_index += 1
        if self.leg_index < len(self.programs):
            self._begin_leg(ctl)
            return
        self.phase = Phase.FITTING
        self._event("fitting", legs=self.request.leg_names, leg_seconds=dict(self.leg_seconds))
        from estimator.registry import DEFAULT_OE_MODEL

        args = (self.request, self.programs, (self.robot.femur.length, self.robot.tibia.length), str(DEFAULT_OE_MODEL))
        self._fit_job = self.jobs.run(fit_job, *args, then=self._estimators)

    def _estimators(self, summary: dict) -> tuple[dict, dict]:
        """In the helper thread, once the files are written: the estimators to load, per leg,
        each under the guard as `estimator load` builds them (reading the model file back)."""
        if not self.request.load:
            return summary, {}
        from estimator.guarded import GuardedEstimator, GuardPolicy

        build = self._build
        if build is None:
            from scarabd.config import build_estimator

            build = lambda spec: build_estimator(spec, self.robot)  # noqa: E731
        policy = self._policy or GuardPolicy()
        return summary, {leg: GuardedEstimator(build(f"oe:{path}"), policy) for leg, path in summary["models"].items()}

    def _fitted(self, ctl, job: Job) -> None:
        self.jobs.close()
        if job.error is not None:
            self._fail(f"fit: {job.error}")
            return
        summary, estimators = job.result
        self.result = summary
        if estimators:
            install = getattr(ctl.estimator, "install", None)  # scarabd.estimator_slots.EstimatorSlots
            if install is None:
                summary["load_error"] = "this controller has no estimator slots: not loaded"
            else:
                for leg, estimator in estimators.items():
                    install(estimator, [LEG_NAMES.index(leg)], "active", estimator.policy)
                    self.loaded.append(leg)
        self.phase = Phase.DONE
        self._event("done", out=summary.get("out"), log=summary.get("log"), models=summary.get("models"),
                    spec=summary.get("spec"), loaded=list(self.loaded), levels=summary.get("levels"),
                    leg_seconds=dict(self.leg_seconds), fit_s=summary.get("fit_s"),
                    load_error=summary.get("load_error"))

    # --- ending early -----------------------------------------------------------------------------
    def abort(self, ctl, reason: str, *, return_home: bool = False) -> None:
        """End the run. A moving leg stops where it is (the controller's feet follow its goals,
        so what the controller does next starts from there), or, return_home (the operator's
        abort while it holds), goes back to its hold position first. A run fitting finishes
        its files, but nothing is loaded."""
        if self.finished:
            return
        self.reason = reason
        leg = self.moving_leg
        if self.phase is Phase.FITTING:
            self.jobs.close()
            self.phase = Phase.ABORTED
            self._event("aborted", reason=reason, files="the fit was running: its files may still appear")
            return
        if leg is not None:
            j = slice(3 * leg, 3 * leg + 3)
            foot = np.array(self.kin[leg].fk(ctl.goals[j]))
            ctl.feet[leg] = self.kin[leg].leg_to_body(foot)
            if return_home and self.phase is Phase.SWINGING:
                hold = np.array(self.kin[leg].fk(self.hold_goals[j]))
                steps = max(1, math.ceil(float(np.linalg.norm(hold - foot)) / RETURN_STEP))
                self._home = (leg, foot, hold, steps, 0)
                self.phase = Phase.RETURNING
                self._event("returning", leg=LEG_NAMES[leg], reason=reason)
                return
            ctl.steppers[leg].state = LegState.STANCE
        self.jobs.close()
        self.phase = Phase.ABORTED
        self._event("aborted", reason=reason, swings_done=self.total_done)

    def _return_tick(self, ctl) -> None:
        leg, start, hold, steps, done = self._home
        done += 1
        j = slice(3 * leg, 3 * leg + 3)
        if done >= steps:
            ctl.goals[j] = self.hold_goals[j]
        else:
            ctl.goals[j] = self.kin[leg].ik_nearest(start + (hold - start) * (done / steps))
        ctl.feet[leg] = self.kin[leg].leg_to_body(self.kin[leg].fk(ctl.goals[j]))
        self._home = (leg, start, hold, steps, done)
        if done >= steps:
            ctl.steppers[leg].state = LegState.STANCE
            self._home = None
            self.jobs.close()
            self.phase = Phase.ABORTED
            self._event("aborted", reason=self.reason, swings_done=self.total_done)

    def _fail(self, error: str) -> None:
        self.reason = error
        self.jobs.close()
        self.phase = Phase.FAILED
        self._event("failed", error=error)


# --- the fit (in the child process) -------------------------------------------------------------------


def write_air_swing_log(path: Path, meta: dict, programs: list[LegProgram]) -> str:
    """The recorded swings as scarab-log v1 (DESIGN 5.1), with an extra `descending` column (the
    gait checks for contact on that row; readers ignore unknown columns), written whole or not
    at all (hal.files.atomic_open). -> the data's sha256 as `lab.logio.JointLog.sha256` computes
    it, so a model can name the log it came from."""
    for key, value in meta.items():  # the header's own rule: values run to the next ' key='
        text = str(value)
        if "\n" in text or "=" in text:
            raise ValueError(f"log header {key}={text!r}: values may not hold '=' or newlines")
    header = "# scarab-log v1 " + " ".join(f"{k}={' '.join(str(v).split())}" for k, v in meta.items())
    t = np.concatenate([p.t for p in programs])
    set_q = np.concatenate([p.set for p in programs])
    meas = np.concatenate([p.meas for p in programs])
    legs = [LEG_NAMES[p.leg] for p in programs for _ in range(len(p.t))]
    desc = np.concatenate([p.descending[p.row >= 0] for p in programs])
    stale = np.concatenate([p.stale for p in programs])
    with files.atomic_open(path, text=True) as f:  # whole or not at all, fsynced (hal.files)
        f.write(header + "\n" + ",".join(LOG_COLUMNS) + "\n")
        for k in range(len(t)):
            f.write(",".join([repr(float(t[k])), legs[k], *(repr(float(v)) for v in set_q[k]),
                              *(repr(float(v)) for v in meas[k]), "1" if desc[k] else "0",
                              "1" if stale[k] else "0"]) + "\n")
    h = hashlib.sha256((",".join(JOINT_NAMES) + "\n").encode())
    for a in (t, set_q, meas):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    h.update(",".join(legs).encode())
    return h.hexdigest()


def _write_json(path: Path, doc: dict) -> None:
    files.write_text_atomic(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def _levels(cal) -> dict:
    return {"drift": cal.drift.tolist(), "cusum_h": cal.cusum_h.tolist(), "r_max": cal.r_max.tolist()}


def fit_job(request: CalibrationRequest, programs: list[LegProgram], lever: tuple[float, float],
            base_model: str) -> dict:
    """In the child: write the log, calibrate the base model on each leg's recorded swings
    (`estimator.oe.calibrate_on_swings`: numpy only, the online adaptation's fitting), write one
    model per leg and the summary; -> the summary."""
    from estimator.oe import FreeRunModel, RecordedSwing, calibrate_on_swings
    from estimator.oe_decision import FootLever

    t0 = time.perf_counter()
    out = Path(request.out_dir)
    names = request.leg_names
    meta = {"period": f"{DT:g}", "source": "scarabd calibrate: the gait's swings in the air, recorded on the robot",
            "recorded_by": "scarabd", "legs": ",".join(names), "swings": request.swings, "seed": request.seed,
            "support": request.support, "hal": request.hal, "date": request.date}
    log_sha = write_air_swing_log(out / LOG_NAME, meta, programs)
    base = FreeRunModel.load(base_model)
    foot = FootLever(*lever)
    models, levels, stats = {}, {}, {}
    for prog in programs:
        leg = LEG_NAMES[prog.leg]
        # a swing with a reading that was not fresh (a reply lost on the bus) is left out
        clean = [(a, d, b) for a, d, b in prog.bounds if not prog.stale[a:b].any()]
        if len(clean) < 3:
            raise ValueError(f"{leg}: only {len(clean)} of {len(prog.bounds)} swings were read afresh at every "
                             "tick; too few to calibrate on (is the bus dropping replies?)")
        swings = [RecordedSwing(prog.set[a:b].copy(), prog.meas[a:b].copy(), d - a) for a, d, b in clean]
        sc = calibrate_on_swings(base, swings, foot)
        model = sc.model
        model.leg = leg
        model.meta = {"calibration": "robot air-swing descents, held out", "base_model": Path(base_model).name,
                      "fit": "estimator.oe.calibrate_on_swings (online adaptation replay, numpy)",
                      "fit_swings": len(sc.fit), "held_out_swings": len(sc.held_out),
                      "stale_swings": len(prog.bounds) - len(clean), **sc.stats}
        model.provenance = {"levels_source": LEVELS_SOURCE, "date": request.date, "swings": request.swings,
                            "legs": names, "leg": leg, "support": request.support, "hal": request.hal,
                            "log": LOG_NAME, "log_sha256": log_sha, "held_out_every": 3, "seed": request.seed + prog.leg}
        path = out / model_name(leg)
        model.save(path, data_sha256=log_sha)
        models[leg] = str(path)
        levels[leg] = _levels(model.calibration)
        stats[leg] = {"stale_swings": len(prog.bounds) - len(clean),
                      **{k: sc.stats[k] for k in ("accepted", "refused", "held_out_descent_samples",
                                                  "held_out_rms_base", "held_out_rms")}}
    # six files name the estimator of the whole robot (`scarab walk --estimator SPEC`); fewer
    # legs are loaded leg by leg (`scarabctl estimator load FILE --leg LEG`)
    spec = "oe:" + ",".join(models[leg] for leg in LEG_NAMES) if len(models) == len(LEG_NAMES) else None
    summary = {"schema": SCHEMA, "out": str(out), "log": str(out / LOG_NAME), "log_sha256": log_sha,
               "models": models, "spec": spec, "request": {**asdict(request), "legs": names},
               "base_model": base_model, "base_levels": _levels(base.calibration), "levels": levels,
               "fit": stats, "fit_s": round(time.perf_counter() - t0, 3), "levels_source": LEVELS_SOURCE}
    _write_json(out / SUMMARY_NAME, summary)
    return summary
