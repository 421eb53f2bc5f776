"""The pure controller: lifecycle (sit, stand, walk), the adaptive gait, IK to 18 goals.

It does no I/O and reads no clock: `step(measured)` is called once per 10 ms tick with the 18
joint positions just read and returns the 18 goals to write, so the daemon (real time) and the
offline tools (lockstep with the physics world) run the same code. Walking follows the adaptive
gait of Faigl & Cizek (seed section 3.3, Fig. 5 and 9): in each gait frame the frame's legs
swing (gait.leg_stepper) while the others stand; when all are down, a body phase levels the
body on the actual footholds and moves it along the command. The regular gait is the same
cycle open loop: swings end on the expected ground and the body is not levelled.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from gait.body import BodyPhase, FeetMove, body_step, fit_plane, plane_normal
from gait.contact import ContactEstimator, Estimate
from gait.kinematics import LegKinematics, ik_nearest_all, robot_kinematics
from gait.leg_stepper import LegState, LegStepper, SwingRecord
from gait.modes import CommandRejected, FramePhase, GaitMode, GaitSettings, RobotState, Velocity
from gait.odometry import LegOdometry
from gait.patterns import gait_pattern, without_leg
from gait.robot import LEG_NAMES, Robot
from gait.strides import DT, StridePlanner
from gait.trajectory import SwingPath, SwingShape

__all__ = [
    "DT", "CommandRejected", "Controller", "FramePhase", "GaitMode", "GaitSettings", "LegState",
    "LegStepper", "RobotState", "SwingRecord", "Velocity",
]

# Fraction of the way the odometry's vertical moves toward the foothold plane's normal per body
# phase: ~10 frames to forget a drift, so one bump under one foot tilts the estimate little.
# Levelling itself uses the foothold plane (docs/design/gait-controller.md).
UP_CORRECTION_GAIN = 0.1
# The pose is a fit to the standing feet, not an integral, and the body moves over them only in
# the body phase (in a swing phase the stance feet stand still in the body frame): it is refitted
# when feet land and at 10 Hz during the body phase, in ticks that plan no swing.
ODOMETRY_EVERY = 10


class Controller:
    """The whole-robot controller, stepped once per tick. Per-leg state lives in `steppers`
    (one LegStepper per leg); `leg_states`, `contact` and `estimates` are views of it."""

    def __init__(
        self,
        robot: Robot,
        estimator: ContactEstimator,
        *,
        gait: str = "tripod",
        mode: str = "adaptive",
        swing: str = "triangle",
        history: int = 256,
    ):
        self.robot = robot
        self.kin: tuple[LegKinematics, ...] = robot_kinematics(robot)
        self.g = robot.gait
        self._stand_feet = self._pose(self.g.stand_reach, self.g.stand_height)
        self.strides = StridePlanner(self.g, self._stand_feet)
        self.estimator = estimator
        self.settings = GaitSettings(gait_pattern(gait), GaitMode(mode), SwingShape(swing))
        self._pending: GaitSettings | None = None
        self.tick = 0
        self.state = RobotState.SITTING
        self.velocity = Velocity()
        self.steppers = tuple(LegStepper(k, kin) for k, kin in enumerate(self.kin))
        self._swinging: tuple[LegStepper, ...] = ()  # this frame's swinging legs, in frame order
        self.phase = FramePhase.SWING
        self.frame = 0
        self.feet = self.sit_feet()  # (6, 3) commanded stance feet, body frame
        self.goals = self._ik_all(self.feet)
        self.measured = self.goals.copy()
        self.swings: deque[SwingRecord] = deque(maxlen=history)
        self.swing_count = 0
        self._motion: FeetMove | None = None
        self._body: BodyPhase | None = None
        self._ahead = None  # the plans of the next frame's swings, in progress (_plans_ahead)
        self._levelling: tuple | None = None  # what the next body phase levels on (_begin_body)
        self._stop_requested = False
        self.odometry = LegOdometry()
        self.disabled_leg: int | None = None  # a leg out of the gait (safety: a failed servo)
        self._tuck: tuple[np.ndarray, np.ndarray] | None = None  # its (foot, joints) while off
        self._landing: np.ndarray | None = None  # measured feet of a landing, for the odometry
        self._landed: list[int] = []

    # --- per-leg views ---------------------------------------------------------------------
    @property
    def leg_states(self) -> list[LegState]:
        return [st.state for st in self.steppers]

    @property
    def contact(self) -> np.ndarray:
        """(6,) bool: the contact decision of each leg's last swing tick (cleared at the body phase)."""
        return np.array([st.contact for st in self.steppers], dtype=bool)

    @property
    def estimates(self) -> list[Estimate | None]:
        return [st.estimate for st in self.steppers]

    def _set_leg_states(self, state: LegState) -> None:
        for st in self.steppers:
            st.state = state

    # --- poses ---------------------------------------------------------------------------
    def _pose(self, reach: float, height: float) -> np.ndarray:
        return np.array([k.leg_to_body((reach, 0.0, -height)) for k in self.kin])

    def sit_feet(self) -> np.ndarray:
        return self._pose(self.g.sit_reach, self.g.sit_height)

    def stand_feet(self) -> np.ndarray:
        return self._stand_feet.copy()

    def sit_joints(self) -> np.ndarray:
        """The 18 joint angles of the sitting pose (the robot's power-up pose)."""
        return self._ik_all(self.sit_feet())

    def _ik_all(self, feet: np.ndarray) -> np.ndarray:
        return ik_nearest_all(self.kin, feet)

    def _ik(self, leg: int, p_body: np.ndarray) -> np.ndarray:
        # Planned feet stay inside the workspace (clamped strides); the nearest-point IK only
        # guards against the odd sample just outside it, and never returns a NaN.
        return self.kin[leg].ik_nearest_body(p_body)

    def _feet_of(self, joints: np.ndarray) -> np.ndarray:
        """(6, 3) body-frame feet of 18 joint angles (forward kinematics of each leg)."""
        return np.array(self._feet_rows(joints))

    def _feet_rows(self, joints: np.ndarray) -> list[tuple[float, float, float]]:
        """`_feet_of` as rows of 3 floats."""
        q = joints.tolist()
        return [k.foot_body(*q[3 * i : 3 * i + 3]) for i, k in enumerate(self.kin)]

    # --- commands (validated here; the daemon maps CommandRejected to an error reply) ------
    def stand(self) -> None:
        if self.state in (RobotState.STANDING, RobotState.STANDING_UP, RobotState.WALKING):
            return
        self._move_feet(self.stand_feet(), RobotState.STANDING_UP)

    def sit(self) -> None:
        if self.state in (RobotState.SITTING, RobotState.SITTING_DOWN):
            return
        if self.state is RobotState.WALKING:
            raise CommandRejected("stop walking before sitting down")
        self._move_feet(self.sit_feet(), RobotState.SITTING_DOWN)

    def walk(self, vx: float, vy: float, yaw_rate: float) -> Velocity:
        if self.state not in (RobotState.STANDING, RobotState.WALKING):
            raise CommandRejected(f"cannot walk while {self.state.value}; stand up first")
        self.velocity = self.clamp_velocity(Velocity(vx, vy, yaw_rate))
        self._stop_requested = False
        if self.state is RobotState.STANDING:
            self.state = RobotState.WALKING
            self._begin_frame()
        return self.velocity

    def stop(self) -> None:
        """Stop walking: the current frame finishes (feet down), then the robot stands."""
        self.velocity = Velocity()
        if self.state is RobotState.WALKING:
            self._stop_requested = True

    def set_gait(self, name: str) -> None:
        if self.disabled_leg is not None:
            raise CommandRejected(f"walking on five legs ({LEG_NAMES[self.disabled_leg]} is off): the gait is fixed")
        self._queue(gait=gait_pattern(name))

    def set_mode(self, name: str) -> None:
        try:
            mode = GaitMode(name)
        except ValueError:
            raise ValueError(f"unknown mode {name!r}; modes are adaptive, regular") from None
        self._queue(mode=mode)

    def set_swing(self, name: str) -> None:
        try:
            shape = SwingShape(name)
        except ValueError:
            names = ", ".join(s.value for s in SwingShape)
            raise ValueError(f"unknown swing shape {name!r}; shapes are {names}") from None
        self._queue(shape=shape)

    def set_estimator(self, estimator: ContactEstimator) -> None:
        """Takes effect at the next tick; swings in progress restart the new estimator's state."""
        self.estimator = estimator
        for st in self._swinging:
            st.restart_estimator(estimator, self.measured, self.goals)

    def _queue(self, **changes) -> None:
        base = self._pending or self.settings
        new = GaitSettings(**{**base.__dict__, **changes})
        if self.state is RobotState.WALKING:
            self._pending = new  # applied at the next frame boundary
        else:
            self.settings = new

    # --- velocity limits (gait.strides) ------------------------------------------------------
    def frame_duration(self) -> float:
        """Nominal duration of one gait frame on flat ground, s."""
        return self.strides.frame_duration(self.settings.shape)

    def cycle_strides(self, v: Velocity) -> np.ndarray:
        """(6, 2) foot travel per gait cycle in the body frame at velocity v."""
        return self.strides.cycle_strides(v, self.settings)

    def clamp_velocity(self, v: Velocity) -> Velocity:
        """Scale the command so that no foot travels more than max_stride per cycle."""
        return self.strides.clamp_velocity(v, self.settings)

    def max_speed(self) -> float:
        """Fastest forward speed the current gait allows, m/s."""
        return self.clamp_velocity(Velocity(10.0, 0.0, 0.0)).vx

    # --- the tick ------------------------------------------------------------------------------
    def step(self, measured: np.ndarray) -> np.ndarray:
        """One control tick: measured (18,) rad -> goals (18,) rad."""
        self.tick += 1
        self.measured = np.asarray(measured, dtype=float)
        if self.state in (RobotState.STANDING_UP, RobotState.SITTING_DOWN):
            self._step_motion()
        elif self.state is RobotState.WALKING:
            if self.phase is FramePhase.SWING:
                self._step_swing()
            else:
                self._step_body()
        if self.disabled_leg is not None and self.state is not RobotState.SITTING_DOWN:
            self._keep_tucked()
        return self.goals

    def _move_feet(self, target: np.ndarray, state: RobotState) -> None:
        ticks = max(1, round(self.g.stand_duration / DT))
        self._motion = FeetMove(self.feet.copy(), target, ticks)
        self.state = state
        self._set_leg_states(LegState.MOVE)

    def _step_motion(self) -> None:
        m = self._motion
        m.tick += 1
        self.feet = m.feet()
        self.goals = self._ik_all(self.feet)
        if m.done:
            self._motion = None
            self.state = (
                RobotState.STANDING if self.state is RobotState.STANDING_UP else RobotState.SITTING
            )
            self._set_leg_states(LegState.STANCE)
            if self.state is RobotState.STANDING:
                self.odometry.reset(self._feet_of(self.measured))

    # --- walking: frames -----------------------------------------------------------------------
    def _begin_frame(self) -> None:
        if self._pending is not None:
            if self._pending.gait != self.settings.gait:
                self.frame = 0
            self.settings, self._pending = self._pending, None
        if self._stop_requested:
            self._stop_requested = False
            self.state = RobotState.STANDING
            self._set_leg_states(LegState.STANCE)
            return
        self.phase = FramePhase.SWING
        strides = self.strides.cycle_stride_rows(self.velocity, self.settings)
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        for st in self.steppers:
            st.end_swing()
        self._swinging = tuple(self.steppers[leg] for leg in self.settings.gait.swinging(self.frame))
        for st in self._swinging:
            target = self.strides.target(st.index, strides)
            path = self._planned_swing(st, self.feet[st.index], target, adaptive)
            # IK of one path point per tick (in _step_swing), not of the whole path here: the
            # whole frame's IK in its first tick would overrun the 10 ms tick.
            self.odometry.lift(st.index)
            st.begin_swing(path, self.tick, self.estimator, self.measured, self.goals)

    def _plan(self, start: np.ndarray, target: np.ndarray, adaptive: bool) -> SwingPath:
        return self.strides.plan(self.settings.shape, start, target, adaptive)

    def _planned_swing(self, st: LegStepper, start: np.ndarray, target: np.ndarray, adaptive: bool) -> SwingPath:
        """The swing planned ahead during the body phase if it is still the one wanted, else
        planned now."""
        path = st.take_planned(self.settings, adaptive, start, target)
        return self._plan(start, target, adaptive) if path is None else path

    def _plans_ahead(self):
        """Generator: the next frame's swings, planned during this body phase a piece at a
        time (`StridePlanner.plan_steps`), one piece per body tick that neither levels nor
        refits the odometry, the pieces as many as fill those ticks: planning a frame's swings
        in its first tick would make that tick the controller's slowest by far. A frame that is
        not a plain continuation (a stop or a change pending) plans for itself; so does one
        whose plan is not ready or no longer the one wanted."""
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        strides = self.strides.cycle_stride_rows(self.velocity, self.settings)
        legs = self.settings.gait.swinging(self.frame + 1)
        free = sum(1 for k in range(3, self._body.ticks + 1) if k % ODOMETRY_EVERY != ODOMETRY_EVERY // 2)
        pieces = max(1, free // max(1, len(legs)))
        for leg in legs:
            foot = self._body.final_foot(leg)  # where this phase leaves it
            target = self.strides.target(leg, strides)
            path = yield from self.strides.plan_steps(self.settings.shape, foot, target, adaptive, pieces)
            self.steppers[leg].planned = (self.settings, adaptive, foot, target, path)
            yield

    def _plan_ahead(self) -> None:
        """One piece of the plans ahead (`_plans_ahead`)."""
        if self._stop_requested or self._pending is not None:
            self._ahead = None
        if self._ahead is not None:
            try:
                next(self._ahead)
            except StopIteration:
                self._ahead = None

    def _step_swing(self) -> None:
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        for st in self._swinging:
            if st.held is not None:
                continue
            record = st.step_swing(self.tick, self.estimator, self.measured, self.goals, adaptive)
            if record is not None:
                self.swings.append(record)
                self.swing_count += 1
        if all(st.held is not None for st in self._swinging):
            self._begin_body()

    def _begin_body(self) -> None:
        """The last swinging foot is down: the body phase begins. What it levels on and how far
        it moves are taken now; the levelling itself is computed in the phase's first tick and
        the odometry of the landing in its second, so that this tick, which already ends a
        swing, does neither."""
        measured_feet = self._feet_rows(self.measured)
        self._landing = measured_feet  # odometry: _update_odometry_after_landing
        self._landed = [st.index for st in self._swinging if st.held_reason != "final"]
        for st in self._swinging:
            self.feet[st.index] = st.kin.foot_body(*st.held.tolist())
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        footholds = measured_feet if adaptive else None
        if footholds is not None and self.disabled_leg is not None:  # the tucked foot is no foothold
            footholds = [p for k, p in enumerate(footholds) if k != self.disabled_leg]
        tf = self.frame_duration()
        v = self.velocity
        self._levelling = (footholds, self.feet.copy(), (v.vx * tf, v.vy * tf), v.yaw_rate * tf)
        self._body, self._ahead = None, None
        self.phase = FramePhase.BODY
        for st in self.steppers:
            st.state, st.contact = LegState.STANCE, False

    def _plan_body(self) -> BodyPhase:
        """The body phase of the landing's footholds and motion (`_begin_body`); the plans ahead
        of the next frame's swings start with it."""
        footholds, start, displacement, yaw = self._levelling
        self._levelling = None
        transform = body_step(
            footholds, stand_height=self.g.stand_height, max_tilt=self.g.max_level_tilt,
            max_lift=self.g.search_depth, displacement=displacement, yaw=yaw,
        )
        self._ahead = self._plans_ahead()
        return BodyPhase(transform, start, max(1, round(self.g.body_duration / DT)))

    def _update_odometry_after_landing(self) -> None:
        """The pose at the instant the feet landed, in the body phase's second tick (the first
        levels the body)."""
        feet, self._landing = self._landing, None
        self.odometry.update(feet)
        for leg in self._landed:  # a foot that found nothing stays out until it lands again
            self.odometry.land(leg, feet[leg])
        if self.settings.mode is GaitMode.ADAPTIVE:
            self.odometry.correct_up(plane_normal(fit_plane(feet)), UP_CORRECTION_GAIN)

    def _step_body(self) -> None:
        if self._body is None:
            self._body = self._plan_body()
        body = self._body
        body.tick += 1
        k = body.tick
        if self._landing is not None and (k >= 2 or body.done):
            self._update_odometry_after_landing()
        elif k % ODOMETRY_EVERY == ODOMETRY_EVERY // 2:  # body ticks 5, 15, 25
            self.odometry.update(self._feet_rows(self.measured))
        elif k > 2:  # tick 1 levels, tick 2 updates the odometry after the landing
            self._plan_ahead()
        rows = body.feet_rows()
        self.feet = np.array(rows)
        self.goals = ik_nearest_all(self.kin, rows)
        if body.done:
            self._body, self._ahead = None, None
            self.frame += 1
            self._begin_frame()

    # --- safety: five legs, hold -------------------------------------------------------------
    def disable_leg(self, leg: int) -> None:
        """Take `leg` out of the gait for good (its servo failed): the others walk the pentapod
        order over five legs, one leg swinging at a time, from the next frame; the leg is tucked
        up a swing height above its stance foot and left out of the levelling."""
        if self.disabled_leg is not None:
            raise CommandRejected(f"{LEG_NAMES[self.disabled_leg]} is already off; two legs off cannot walk")
        self.disabled_leg = leg
        foot = self.stand_feet()[leg] + np.array([0.0, 0.0, self.g.swing_height])
        self._tuck = (foot, self._ik(leg, foot))
        self.odometry.lift(leg)
        self._queue(gait=without_leg(gait_pattern("pentapod"), leg))

    def _keep_tucked(self) -> None:
        st = self.steppers[self.disabled_leg]
        foot, q = self._tuck
        self.feet[st.index] = foot
        self.goals[st.joints] = q
        st.state = LegState.OFF

    def hold(self) -> None:
        """Stop the gait where it is and hold every joint (the robot was lifted): no swing goes
        on into the air, nothing moves until release() or a sit/stand command."""
        if self.state not in (RobotState.STANDING, RobotState.WALKING):
            return
        self.state = RobotState.HOLDING
        self.velocity = Velocity()
        self._stop_requested = False
        for st in self.steppers:
            st.end_swing()
            st.planned, st.contact = None, False
        self._swinging = ()
        self._body, self._ahead, self._levelling = None, None, None
        self.phase = FramePhase.SWING
        # Where the goals hold the feet: stand() / sit() move on from there.
        self.feet = self._feet_of(self.goals)
        self._set_leg_states(LegState.STANCE)

    def adopt(self, measured: np.ndarray) -> None:
        """Take over a robot found holding torque in whatever pose it is (a previous controller
        died): hold the measured joints; sit() or stand() move on from there."""
        self.measured = np.asarray(measured, dtype=float).copy()
        self.goals = self.measured.copy()
        self.feet = self._feet_of(self.goals)
        self.state = RobotState.HOLDING
        self.velocity = Velocity()
        self._set_leg_states(LegState.STANCE)

    def release(self) -> None:
        """Back on the ground after a hold: move the feet to the stand pose, then stand."""
        if self.state is RobotState.HOLDING:
            self._move_feet(self.stand_feet(), RobotState.STANDING_UP)

    # --- introspection -----------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Plain-data view of the controller state for telemetry (no numpy objects). Built every
        tick: enum values are read as `_value_` (the `value` property costs more than the
        dict entries)."""
        legs = {}
        for st in self.steppers:
            est = st.estimate
            legs[LEG_NAMES[st.index]] = {
                "state": st.state._value_,
                "contact": bool(st.contact),
                "expected": None if est is None else [float(v) for v in est.expected],
                "error": None if est is None else [float(v) for v in est.error],
            }
        settings, v, estimator = self.settings, self.velocity, self.estimator
        return {
            "tick": self.tick,
            "state": self.state._value_,
            "gait": settings.gait.name,
            "mode": settings.mode._value_,
            "swing": settings.shape._value_,
            "phase": self.phase._value_,
            "frame": self.frame,
            "velocity": [v.vx, v.vy, v.yaw_rate],
            "legs": legs,
            "goals": self.goals.tolist(),
            "measured": self.measured.tolist(),
            "estimator": getattr(estimator, "name", type(estimator).__name__),
            # per-leg active / fallback / shadow, from an estimator that reports it (hot swap)
            "estimator_detail": estimator.telemetry() if hasattr(estimator, "telemetry") else None,
            "swings": self.swing_count,
            "disabled_leg": None if self.disabled_leg is None else LEG_NAMES[self.disabled_leg],
        }
