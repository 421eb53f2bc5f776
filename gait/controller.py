"""The pure controller: lifecycle (sit, stand, walk), the adaptive gait, IK to 18 goals.

It does no I/O and reads no clock: `step(measured)` is called once per 10 ms tick with the 18
joint positions just read and returns the 18 goals to write. The daemon steps it in real time,
the offline tools in lockstep with the physics world, faster than real time.

Walking follows the adaptive gait of Faigl & Cizek (seed section 3.3, Fig. 5 and 9): in each
gait frame the frame's legs swing along a Cartesian path while the others stand; a descending
leg is checked for contact every tick and, on contact, holds its current joint positions; a leg
that meets nothing stops at a final position `search_depth` below the expected ground. When all
swinging legs are down, a body phase levels the body on the actual footholds (height and
attitude) and moves it along the commanded velocity. The regular gait is the same cycle open
loop: swings end on the expected ground and the body is not levelled.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

from gait.body import FootTransform, body_step, fit_plane, plane_normal
from gait.contact import ContactEstimator, Estimate
from gait.kinematics import LegKinematics, ik_nearest_all, robot_kinematics
from gait.odometry import LegOdometry
from gait.patterns import GaitPattern, gait_pattern, without_leg
from gait.robot import LEG_NAMES, Robot
from gait.trajectory import SwingPath, SwingShape, plan_swing

DT = 0.01  # s, the control tick
# Fraction of the way the odometry's vertical moves toward the foothold plane's normal per body
# phase: ~10 frames to forget a drift, so one bump under one foot tilts the estimate little.
# (Levelling itself uses the foothold plane: in simulated walks the odometry's vertical drifted
# by up to 0.03 rad and levelling on it tilted the trunk more than levelling on the plane.)
UP_CORRECTION_GAIN = 0.1
# The pose is a fit to the standing feet, not an integral, and the body moves over them only in
# the body phase (in a swing phase the stance feet stand still in the body frame): it is refitted
# when feet land and at 10 Hz during the body phase, in ticks that plan no swing.
ODOMETRY_EVERY = 10


class RobotState(str, Enum):
    SITTING = "sitting"
    STANDING_UP = "standing_up"
    STANDING = "standing"
    WALKING = "walking"
    SITTING_DOWN = "sitting_down"
    HOLDING = "holding"  # gait stopped where it was (the robot was lifted); see hold()


class LegState(str, Enum):
    STANCE = "stance"
    SWING_UP = "swing_up"  # lifting and moving forward: no contact check
    SWING_DOWN = "swing_down"  # descending: contact checked every tick
    HOLD = "hold"  # down (contact or final position), waiting for the other swinging legs
    MOVE = "move"  # standing up or sitting down
    OFF = "off"  # taken out of the gait (a failed servo): tucked up, see disable_leg()


class GaitMode(str, Enum):
    ADAPTIVE = "adaptive"
    REGULAR = "regular"


class FramePhase(str, Enum):
    SWING = "swing"
    BODY = "body"


class CommandRejected(ValueError):
    """A command that is not allowed in the current state; the message says why."""


@dataclass(frozen=True)
class Velocity:
    vx: float = 0.0  # m/s, body frame
    vy: float = 0.0
    yaw_rate: float = 0.0  # rad/s

    def is_zero(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0 and self.yaw_rate == 0.0


@dataclass(frozen=True)
class SwingRecord:
    """One finished swing, for evaluation against ground truth and for telemetry."""

    leg: int
    start_tick: int  # first tick of the swing (the first new goal)
    descend_tick: int  # first tick with the contact check active
    touchdown_tick: int  # tick the nominal foothold was commanded
    end_tick: int  # tick the leg stopped
    reason: str  # "contact" (estimator), "final" (no contact found), "open_loop" (regular)


@dataclass
class _Swing:
    path: SwingPath
    start_tick: int
    index: int = -1
    descend_tick: int = -1


@dataclass
class _LegMotion:
    """A straight Cartesian move of all feet (stand-up, sit-down)."""

    start: np.ndarray  # (6, 3) body frame
    end: np.ndarray
    ticks: int
    tick: int = 0


@dataclass
class GaitSettings:
    gait: GaitPattern
    mode: GaitMode
    shape: SwingShape


class Controller:
    """The whole-robot controller, stepped once per tick."""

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
        self._stand_feet: np.ndarray | None = None
        self.g = robot.gait
        self.estimator = estimator
        self.settings = GaitSettings(gait_pattern(gait), GaitMode(mode), SwingShape(swing))
        self._pending: GaitSettings | None = None
        self.tick = 0
        self.state = RobotState.SITTING
        self.velocity = Velocity()
        self.leg_states = [LegState.STANCE] * 6
        self.phase = FramePhase.SWING
        self.frame = 0
        self.feet = self.sit_feet()  # (6, 3) commanded stance feet, body frame
        self.goals = self._ik_all(self.feet)
        self.measured = self.goals.copy()
        self.estimates: list[Estimate | None] = [None] * 6
        self.contact = np.zeros(6, dtype=bool)
        self.swings: deque[SwingRecord] = deque(maxlen=history)
        self.swing_count = 0
        self._swing: dict[int, _Swing] = {}
        self._held: dict[int, np.ndarray] = {}
        self._held_reason: dict[int, str] = {}
        self._motion: _LegMotion | None = None
        self._body: tuple[FootTransform, np.ndarray, int, int] | None = None
        self._stop_requested = False
        self._nominal_ticks: dict[SwingShape, int] = {}
        self.odometry = LegOdometry()
        self.disabled_leg: int | None = None  # a leg out of the gait (safety: a failed servo)
        self._tuck: tuple[np.ndarray, np.ndarray] | None = None  # its (foot, joints) while off
        self._planned: dict[int, tuple] = {}  # leg -> a swing of the next frame, planned ahead
        self._landing: np.ndarray | None = None  # measured feet of a landing, for the odometry
        self._landed: list[int] = []

    # --- poses ---------------------------------------------------------------------------
    def _pose(self, reach: float, height: float) -> np.ndarray:
        return np.array([k.leg_to_body((reach, 0.0, -height)) for k in self.kin])

    def sit_feet(self) -> np.ndarray:
        return self._pose(self.g.sit_reach, self.g.sit_height)

    def stand_feet(self) -> np.ndarray:
        if self._stand_feet is None:  # planned from in control ticks: computed once
            self._stand_feet = self._pose(self.g.stand_reach, self.g.stand_height)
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
        for leg in self._swing:
            i = 3 * leg
            estimator.start_swing(leg, self.measured[i : i + 3], self.goals[i : i + 3])

    def _queue(self, **changes) -> None:
        base = self._pending or self.settings
        new = GaitSettings(**{**base.__dict__, **changes})
        if self.state is RobotState.WALKING:
            self._pending = new  # applied at the next frame boundary
        else:
            self.settings = new

    # --- velocity limits ---------------------------------------------------------------------
    def frame_duration(self) -> float:
        """Nominal duration of one gait frame on flat ground, s."""
        n = self._nominal_swing_ticks()
        return (n + round(self.g.body_duration / DT)) * DT

    def _nominal_swing_ticks(self) -> int:
        shape = self.settings.shape
        if shape not in self._nominal_ticks:
            self._nominal_ticks[shape] = self._plan_nominal_swing(shape)
        return self._nominal_ticks[shape]

    def _plan_nominal_swing(self, shape: SwingShape) -> int:
        neutral = self.stand_feet()[0]
        stride = self.g.max_stride
        end = neutral + np.array([stride / 2, 0.0, 0.0])
        start = neutral - np.array([stride / 2, 0.0, 0.0])
        path = plan_swing(
            shape, start, end, step=self.g.swing_step, height=self.g.swing_height,
            depth=0.0, circumradius=self.g.triangle_circumradius, ramp=self.g.swing_ramp,
        )
        return len(path)

    def cycle_strides(self, v: Velocity) -> np.ndarray:
        """(6, 2) foot travel per gait cycle in the body frame at velocity v."""
        n = len(self.settings.gait.frames)
        tf = self.frame_duration()
        neutral = self.stand_feet()
        # Velocity of a ground point under each foot relative to the body: v + w x p.
        vel = np.column_stack([
            v.vx - v.yaw_rate * neutral[:, 1],
            v.vy + v.yaw_rate * neutral[:, 0],
        ])
        return vel * tf * n

    def clamp_velocity(self, v: Velocity) -> Velocity:
        """Scale the command so that no foot travels more than max_stride per cycle."""
        for name, value in (("vx", v.vx), ("vy", v.vy), ("yaw_rate", v.yaw_rate)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        longest = float(np.linalg.norm(self.cycle_strides(v), axis=1).max())
        if longest <= self.g.max_stride:
            return v
        k = self.g.max_stride / longest
        return Velocity(v.vx * k, v.vy * k, v.yaw_rate * k)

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
        self._motion = _LegMotion(self.feet.copy(), target, ticks)
        self.state = state
        self.leg_states = [LegState.MOVE] * 6

    def _step_motion(self) -> None:
        m = self._motion
        m.tick += 1
        u = m.tick / m.ticks
        s = u * u * (3.0 - 2.0 * u)
        self.feet = m.start + (m.end - m.start) * s
        self.goals = self._ik_all(self.feet)
        if m.tick >= m.ticks:
            self._motion = None
            self.state = (
                RobotState.STANDING if self.state is RobotState.STANDING_UP else RobotState.SITTING
            )
            self.leg_states = [LegState.STANCE] * 6
            if self.state is RobotState.STANDING:
                self.odometry.reset(self._measured_feet())

    # --- walking: frames -----------------------------------------------------------------------
    def _begin_frame(self) -> None:
        if self._pending is not None:
            if self._pending.gait != self.settings.gait:
                self.frame = 0
            self.settings, self._pending = self._pending, None
        if self._stop_requested:
            self._stop_requested = False
            self.state = RobotState.STANDING
            self.leg_states = [LegState.STANCE] * 6
            return
        self.phase = FramePhase.SWING
        strides = self.cycle_strides(self.velocity)
        neutral = self.stand_feet()
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        self._swing.clear()
        self._held.clear()
        self._held_reason.clear()
        for leg in self.settings.gait.swinging(self.frame):
            target = neutral[leg].copy()
            target[:2] += strides[leg] / 2.0
            path = self._planned_swing(leg, self.feet[leg], target, adaptive)
            # IK of one path point per tick (in _step_swing), not of the whole path here: some
            # 600 IK solutions in the frame's first tick cost more than the 10 ms tick.
            self._swing[leg] = _Swing(path, self.tick + 1)
            self.leg_states[leg] = LegState.SWING_UP
            self.odometry.lift(leg)
            i = 3 * leg
            self.estimator.start_swing(leg, self.measured[i : i + 3], self.goals[i : i + 3])

    def _plan(self, start: np.ndarray, target: np.ndarray, adaptive: bool) -> SwingPath:
        return plan_swing(
            self.settings.shape, start, target, step=self.g.swing_step,
            height=self.g.swing_height, depth=self.g.search_depth if adaptive else 0.0,
            circumradius=self.g.triangle_circumradius, ramp=self.g.swing_ramp,
        )

    def _planned_swing(self, leg: int, start: np.ndarray, target: np.ndarray, adaptive: bool) -> SwingPath:
        """The swing planned ahead during the body phase if it is still the one wanted (same
        settings, start and target), else planned now."""
        ahead = self._planned.pop(leg, None)
        if ahead is not None:
            settings, was_adaptive, a_start, a_target, path = ahead
            if (settings == self.settings and was_adaptive == adaptive and np.array_equal(a_start, start)
                    and np.array_equal(a_target, target)):
                return path
        return self._plan(start, target, adaptive)

    def _plan_ahead(self, k: int) -> None:
        """Body tick k plans one swing of the next frame: planning all of them in the frame's
        first tick (~250 us each) would make that tick the controller's slowest by far."""
        if self._stop_requested or self._pending is not None:
            return  # the next frame is not a plain continuation: it plans for itself
        legs = self.settings.gait.swinging(self.frame + 1)
        if not 1 <= k <= len(legs):
            return
        leg = legs[k - 1]
        transform, start, _, _ = self._body
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        foot = transform.apply(start, 1.0)[leg]  # where this body phase leaves the foot
        target = self.stand_feet()[leg].copy()
        target[:2] += self.cycle_strides(self.velocity)[leg] / 2.0
        self._planned[leg] = (self.settings, adaptive, foot, target, self._plan(foot, target, adaptive))

    def _step_swing(self) -> None:
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        for leg, sw in self._swing.items():
            if leg in self._held:
                continue
            i = 3 * leg
            q = self.measured[i : i + 3]
            checking = adaptive and sw.index >= 0 and bool(sw.path.descending[sw.index])
            est = self.estimator.update(leg, self.goals[i : i + 3].copy(), q, checking)
            self.estimates[leg] = est
            self.contact[leg] = checking and est.contact
            if self.contact[leg]:
                self._hold(leg, q.copy(), "contact")
                continue
            sw.index += 1
            if sw.index >= len(sw.path):
                self._hold(leg, self.goals[i : i + 3].copy(), "final" if adaptive else "open_loop")
                continue
            if sw.path.descending[sw.index]:
                self.leg_states[leg] = LegState.SWING_DOWN
                if sw.descend_tick < 0:
                    sw.descend_tick = self.tick
            self.goals[i : i + 3] = self._ik(leg, sw.path.points[sw.index])
        if len(self._held) == len(self._swing):
            self._begin_body()

    def _hold(self, leg: int, q: np.ndarray, reason: str) -> None:
        sw = self._swing[leg]
        i = 3 * leg
        self.goals[i : i + 3] = q
        self._held[leg] = q
        self._held_reason[leg] = reason
        self.leg_states[leg] = LegState.HOLD
        td = sw.start_tick + sw.path.touchdown_index
        self.swings.append(SwingRecord(leg, sw.start_tick, sw.descend_tick, td, self.tick, reason))
        self.swing_count += 1

    def _measured_feet(self) -> np.ndarray:
        return np.array([self.kin[k].fk_body(self.measured[3 * k : 3 * k + 3]) for k in range(6)])

    def _begin_body(self) -> None:
        measured_feet = self._measured_feet()
        self._landing = measured_feet  # odometry: next tick (_update_odometry_after_landing)
        self._landed = [leg for leg in self._held if self._held_reason[leg] != "final"]
        for leg, q in self._held.items():
            self.feet[leg] = self.kin[leg].fk_body(q)
        adaptive = self.settings.mode is GaitMode.ADAPTIVE
        footholds = measured_feet if adaptive else None
        if footholds is not None and self.disabled_leg is not None:
            footholds = np.delete(footholds, self.disabled_leg, axis=0)  # the tucked foot is no foothold
        tf = self.frame_duration()
        v = self.velocity
        transform = body_step(
            footholds, stand_height=self.g.stand_height, max_tilt=self.g.max_level_tilt,
            max_lift=self.g.search_depth, displacement=np.array([v.vx, v.vy]) * tf,
            yaw=v.yaw_rate * tf,
        )
        ticks = max(1, round(self.g.body_duration / DT))
        self._body = (transform, self.feet.copy(), ticks, 0)
        self.phase = FramePhase.BODY
        self.leg_states = [LegState.STANCE] * 6
        self.contact[:] = False

    def _update_odometry_after_landing(self) -> None:
        """The pose at the instant the feet landed, one tick late: the landing tick already
        levels the body, and the odometry (an SVD) would make it the slowest tick."""
        feet, self._landing = self._landing, None
        self.odometry.update(feet)
        for leg in self._landed:  # a foot that found nothing stays out until it lands again
            self.odometry.land(leg, feet[leg])
        if self.settings.mode is GaitMode.ADAPTIVE:
            self.odometry.correct_up(plane_normal(fit_plane(feet)), UP_CORRECTION_GAIN)

    def _step_body(self) -> None:
        if self._landing is not None:
            self._update_odometry_after_landing()
        transform, start, ticks, k = self._body
        k += 1
        self._plan_ahead(k - 1)  # tick 1 updates the odometry: plan from tick 2
        if k % ODOMETRY_EVERY == ODOMETRY_EVERY // 2:  # body ticks 5, 15, 25: clear of the plans
            self.odometry.update(self._measured_feet())
        u = k / ticks
        s = u * u * (3.0 - 2.0 * u)
        self.feet = transform.apply(start, s)
        self.goals = self._ik_all(self.feet)
        self._body = (transform, start, ticks, k)
        if k >= ticks:
            self._body = None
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
        leg = self.disabled_leg
        foot, q = self._tuck
        self.feet[leg] = foot
        self.goals[3 * leg : 3 * leg + 3] = q
        self.leg_states[leg] = LegState.OFF

    def hold(self) -> None:
        """Stop the gait where it is and hold every joint (the robot was lifted): no swing goes
        on into the air, nothing moves until release() or a sit/stand command."""
        if self.state not in (RobotState.STANDING, RobotState.WALKING):
            return
        self.state = RobotState.HOLDING
        self.velocity = Velocity()
        self._stop_requested = False
        self._swing.clear()
        self._held.clear()
        self._held_reason.clear()
        self._planned.clear()
        self._body = None
        self.phase = FramePhase.SWING
        self.contact[:] = False
        # Where the goals hold the feet: stand() / sit() move on from there.
        self.feet = np.array([self.kin[k].fk_body(self.goals[3 * k : 3 * k + 3]) for k in range(6)])
        self.leg_states = [LegState.STANCE] * 6

    def adopt(self, measured: np.ndarray) -> None:
        """Take over a robot found holding torque in whatever pose it is (a previous controller
        died): hold the measured joints; sit() or stand() move on from there."""
        self.measured = np.asarray(measured, dtype=float).copy()
        self.goals = self.measured.copy()
        self.feet = np.array([self.kin[k].fk_body(self.goals[3 * k : 3 * k + 3]) for k in range(6)])
        self.state = RobotState.HOLDING
        self.velocity = Velocity()
        self.leg_states = [LegState.STANCE] * 6

    def release(self) -> None:
        """Back on the ground after a hold: move the feet to the stand pose, then stand."""
        if self.state is RobotState.HOLDING:
            self._move_feet(self.stand_feet(), RobotState.STANDING_UP)

    # --- introspection -----------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Plain-data view of the controller state for telemetry (no numpy objects)."""
        return {
            "tick": self.tick,
            "state": self.state.value,
            "gait": self.settings.gait.name,
            "mode": self.settings.mode.value,
            "swing": self.settings.shape.value,
            "phase": self.phase.value,
            "frame": self.frame,
            "velocity": [self.velocity.vx, self.velocity.vy, self.velocity.yaw_rate],
            "legs": {
                LEG_NAMES[k]: {
                    "state": self.leg_states[k].value,
                    "contact": bool(self.contact[k]),
                    "expected": None if self.estimates[k] is None else self.estimates[k].expected.tolist(),
                    "error": None if self.estimates[k] is None else self.estimates[k].error.tolist(),
                }
                for k in range(6)
            },
            "goals": self.goals.tolist(),
            "measured": self.measured.tolist(),
            "estimator": getattr(self.estimator, "name", type(self.estimator).__name__),
            # per-leg active / fallback / shadow, from an estimator that reports it (hot swap)
            "estimator_detail": self.estimator.telemetry() if hasattr(self.estimator, "telemetry") else None,
            "swings": self.swing_count,
            "disabled_leg": None if self.disabled_leg is None else LEG_NAMES[self.disabled_leg],
        }
