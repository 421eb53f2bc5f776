"""The daemon's lifecycle and safety rules around the pure Controller.

    UNCONFIGURED --configure--> INACTIVE (torque off, sitting)
    INACTIVE --stand--> ACTIVE (torque on; standing up, standing, walking)
    ACTIVE --sit | shutdown | too many overruns--> STOPPING (stop walking, sit down, torque off)
    STOPPING --seated--> INACTIVE
    any --fault--> ERROR (nothing written; servos hold their last goal) --reset--> INACTIVE

After a restart the daemon comes up INACTIVE: walking always needs an explicit `stand`
(reference 2.3). Torque is only ever turned off from a seated pose, never while standing.
While ACTIVE the safety watches (scarabd.safety) may hold the robot where it is, lifted or
flipped (then at a reduced Torque Limit): `stand` and `walk` wait until its feet carry it
again, and it stands up by itself when they do; tilted past the limit it stops walking until
it is level (docs/design/trunk-safety.md). Lifted (or on its stand), `calibrate` swings one leg
at a time in the air while the others hold (scarabd.calibration); any safety action or leaving
ACTIVE ends it at once (docs/design/calibration.md).

`Supervisor` is owned by the control thread. Its only side effects go through the injected
`torque` callable and the `emit` event sink, so it is stepped in tests without a thread.
"""
from __future__ import annotations

import time
from enum import Enum
from typing import Any, Callable

import numpy as np

from estimator.guarded import GuardPolicy
from gait.controller import CommandRejected, Controller, FramePhase, LegState, RobotState
from gait.robot import joint_name
from scarabd.calibration import DEFAULT_SWINGS, CalibrationRequest, CalibrationRun, ProcessJobs, default_out_dir
from scarabd.calibration import refusal as calibration_refusal
from scarabd.safety import FEMUR, SafetyConfig, SafetyWatch
from scarabd.estimator_slots import EstimatorSlots, parse_legs
from scarabd.trunk_state import TrunkSensor


class Lifecycle(str, Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    STOPPING = "stopping"
    ERROR = "error"


LOST_AFTER_READS = 5  # as the Dynamixel HAL marks a servo lost: at a 2 % bad-reply rate, 3e-9 per tick
_ON_GROUND = (LegState.STANCE, LegState.HOLD)
_LIFT_WATCHED = (RobotState.STANDING, RobotState.WALKING, RobotState.HOLDING)


class Supervisor:
    def __init__(
        self,
        make_controller: Callable[[], Controller],
        torque: Callable[[bool], None],
        emit: Callable[..., None],
        deadman_ns: int,
    ):
        self._make_controller = make_controller
        self.ctl = make_controller()
        self._set_torque = torque
        self.torque_on = False
        self._emit = emit
        self.deadman_ns = deadman_ns
        self.state = Lifecycle.UNCONFIGURED
        self.error: str | None = None
        self.stop_reason: str | None = None
        self.shutdown_requested = False
        self._adopt_pending = False  # configure(held=True): the first tick's measurement is adopted
        self._walk_expires_ns: int | None = None
        self.deadman_stops = 0
        self.last_walk_rx_ns: int | None = None
        self.lost_joints: frozenset[int] = frozenset()
        self._failed_reads = np.zeros(18, dtype=np.int32)
        self._not_lost = np.ones(18, dtype=bool)  # the stale-data watch's joints: all but the lost
        # Set by the daemon when started with --fault-injection: args -> result (control thread).
        self.inject: Callable[[dict], dict] | None = None
        # Safety watches (scarabd.safety); limit_torque(joint, fraction) -> applied, from the HAL.
        self.safety_config = SafetyConfig()
        self.safety = SafetyWatch(self.safety_config)
        self.limit_torque: Callable[[int, float], bool] | None = None
        self.torque_fraction = np.ones(18)  # of each servo's Torque Limit, as applied by limit_torque
        # The lifted and trunk watches: off for a HAL whose legs carry no weight (ideal mirror servos).
        self.watch_lifted = True
        self.trunk_sensor = TrunkSensor(self.ctl.robot)
        self._on_ground = [False] * 6  # per tick: the legs the trunk sensor sums
        self._failed_joints: frozenset[int] = frozenset()  # lost while active: stand waits for them
        # What the temperature/load watch sees, filled by the HAL (health_into) or the loop's health poller.
        self.health_temperature = np.full(18, np.nan)
        self.health_load = np.full(18, np.nan)
        self.health_shutdown = np.zeros(18, dtype=bool)
        # `calibrate` (scarabd.calibration): the run, kept once finished for `status`; what its
        # loaded models run under and where its jobs run (the daemon sets the first two).
        self.calibration: CalibrationRun | None = None
        self.guard_policy = GuardPolicy()
        self.hal_kind = "unknown"
        self.calibration_jobs = ProcessJobs
        self._sample_age = None  # the tick's JointSample.age, from watch()

    def configure_safety(self, config: SafetyConfig) -> None:
        self.safety_config = config.check()
        self.safety = SafetyWatch(config)

    # --- transitions -----------------------------------------------------------------------
    def _torque(self, enabled: bool) -> None:
        self._set_torque(enabled)
        self.torque_on = enabled
        self._emit("torque", enabled=enabled)

    def _enter(self, state: Lifecycle, **why) -> None:
        if state is not Lifecycle.ACTIVE:
            self._abort_calibration(f"lifecycle {state.value}")
        old, self.state = self.state, state
        self._emit("lifecycle", old=old.value, new=state.value, **why)

    def configure(self, held: bool = False) -> None:
        """UNCONFIGURED -> INACTIVE, torque off. held: the HAL found the servos holding torque
        (a previous daemon died with the robot up): dropping it would slam it onto its belly,
        so the robot is adopted where it is and sat down (then torque off, INACTIVE)."""
        if self.state is not Lifecycle.UNCONFIGURED:
            return
        if not held:
            self._torque(False)
            self._enter(Lifecycle.INACTIVE)
            return
        self.torque_on = True
        self._adopt_pending = True
        self._emit("adopted", reason="servos holding torque at start: a previous run left the robot up")
        self._enter(Lifecycle.ACTIVE, reason="adopted")
        self.begin_stop("adopted at start")

    def begin_stop(self, reason: str) -> None:
        """Sit down and turn torque off (the controlled stop of SIGTERM, `sit`, overruns)."""
        self._walk_expires_ns = None
        if self.state is Lifecycle.ACTIVE:
            self.stop_reason = reason
            self._enter(Lifecycle.STOPPING, reason=reason)

    def fail(self, reason: str) -> None:
        if self.state is Lifecycle.ERROR:
            return
        self.error = reason
        self._walk_expires_ns = None
        self._enter(Lifecycle.ERROR, reason=reason)

    def reset(self) -> None:
        """ERROR -> INACTIVE: torque off and a fresh (sitting) controller."""
        if self.state is not Lifecycle.ERROR:
            raise CommandRejected(f"reset only leaves the error state; the daemon is {self.state.value}")
        self._torque(False)
        self.ctl = self._make_controller()
        self.safety = SafetyWatch(self.safety_config)
        self.error = None
        self._enter(Lifecycle.INACTIVE)

    @property
    def finished(self) -> bool:
        """A requested shutdown has completed: seated with torque off (or torque off in error)."""
        return self.shutdown_requested and self.state in (Lifecycle.INACTIVE, Lifecycle.UNCONFIGURED)

    def request_shutdown(self) -> None:
        self.shutdown_requested = True
        if self.state is Lifecycle.ERROR:
            self._torque(False)  # the operator asked to stop; nothing else can be done safely
            self._enter(Lifecycle.INACTIVE, reason="shutdown")
        else:
            self.begin_stop("shutdown")

    # --- commands (validated by scarabd.commands; state rules here) ---------------------------
    def apply(self, cmd: str, args: dict, rx_ns: int) -> dict[str, Any]:
        """Execute one command at a tick boundary; CommandRejected says why it is not allowed."""
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None:
            raise CommandRejected(f"{cmd} is not a control-loop command")
        if self.shutdown_requested and cmd in ("stand", "walk", "calibrate"):
            raise CommandRejected("the daemon is shutting down")
        cal = self.calibration
        if cal is not None and cal.moving:
            if cmd in ("stand", "walk"):
                raise CommandRejected(f"calibrating ({cal.phase.value}): {cmd} waits until it is done; "
                                      "`scarabctl calibrate --abort` (or stop) ends it")
            if cmd == "stop":  # the operator's stop: the leg goes back to its hold position, then it ends
                cal.abort(self.ctl, "stop", return_home=True)
        return handler(args, rx_ns) or {}

    def _require(self, *states: Lifecycle) -> None:
        if self.state not in states:
            extra = f" ({self.error}); send reset" if self.state is Lifecycle.ERROR else ""
            raise CommandRejected(f"not allowed while {self.state.value}{extra}")

    def _cmd_stand(self, args, rx_ns):
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE)
        if self.state is Lifecycle.INACTIVE:
            # Servos whose loss stopped the robot must answer again first (a servo silent while
            # seated, e.g. a slow bus, does not block: the watch judges it once standing).
            off = self.ctl.disabled_leg
            lost = [j for j in sorted(self.lost_joints & self._failed_joints) if off is None or j // 3 != off]
            if lost:
                names = ", ".join(joint_name(j) for j in lost)
                raise CommandRejected(f"servo {names} lost: not standing up until it answers again")
            self.safety.rearm()  # a new stand: the stop-once decisions apply again
            self._restore_torque()  # a flipped robot's soft hold ends with the torque
            self._torque(True)
            self._enter(Lifecycle.ACTIVE, reason="stand")
        else:
            self._refuse_off_its_feet("stand")
        self.ctl.stand()

    def _refuse_off_its_feet(self, cmd: str) -> None:
        refusal = self.safety.refusal(cmd)
        if refusal is not None:
            raise CommandRejected(refusal)

    def _cmd_sit(self, args, rx_ns):
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.STOPPING)
        self.begin_stop("sit")

    def _cmd_walk(self, args, rx_ns):
        if self.state is Lifecycle.INACTIVE:
            raise CommandRejected("cannot walk while inactive (seated, torque off); stand up first")
        self._require(Lifecycle.ACTIVE)
        self._refuse_off_its_feet("walk")
        v = self.ctl.walk(args["vx"], args["vy"], args["yaw_rate"])
        self._walk_expires_ns = rx_ns + self.deadman_ns
        self.last_walk_rx_ns = rx_ns
        requested = (args["vx"], args["vy"], args["yaw_rate"])
        applied = (v.vx, v.vy, v.yaw_rate)
        return {"velocity": list(applied), "clamped": applied != requested}

    def _cmd_stop(self, args, rx_ns):
        self._walk_expires_ns = None
        self.ctl.stop()

    def _cmd_gait(self, args, rx_ns):
        self.ctl.set_gait(args["name"])
        return {"pending": self.ctl.state is RobotState.WALKING}

    def _cmd_mode(self, args, rx_ns):
        self.ctl.set_mode(args["name"])
        return {"pending": self.ctl.state is RobotState.WALKING}

    def _cmd_estimator(self, args, rx_ns):
        # args["estimator"] is built off the control thread (it may load a model file), and
        # args["leg_indices"] / args["policy"] parsed there too: this is a few assignments.
        slots = self.ctl.estimator
        legs = args.get("leg_indices") or parse_legs(args.get("legs", "all"))
        slot = args.get("slot", "active")
        if not isinstance(slots, EstimatorSlots):  # a controller without hot swap (tests, tools)
            if slot != "active" or len(legs) != 6:
                raise CommandRejected("this controller has no estimator slots: only a whole-robot switch")
            self.ctl.set_estimator(args["estimator"])
            return {"estimator": args["name"]}
        result = slots.install(args["estimator"], legs, slot, args.get("policy") or GuardPolicy())
        return {**result, "ctl_tick": self.ctl.tick}

    _cmd_estimator_load = _cmd_estimator

    def _slots(self) -> EstimatorSlots:
        slots = self.ctl.estimator
        if not isinstance(slots, EstimatorSlots):
            raise CommandRejected("this controller has no estimator slots")
        return slots

    def _cmd_estimator_promote(self, args, rx_ns):
        slots = self._slots()
        if slots.shadow_name is None:
            raise CommandRejected("there is no shadow estimator to promote; load one with --shadow first")
        return {**slots.promote(), "ctl_tick": self.ctl.tick}

    def _cmd_estimator_drop_shadow(self, args, rx_ns):
        return {**self._slots().drop_shadow(), "ctl_tick": self.ctl.tick}

    def _cmd_estimator_rearm(self, args, rx_ns):
        legs = args.get("leg_indices") or parse_legs(args.get("legs", "all"))
        return {**self._slots().rearm(legs), "ctl_tick": self.ctl.tick}

    def _cmd_calibrate(self, args, rx_ns):
        """Start a calibration (scarabd.calibration); the preconditions refuse with one line."""
        legs = args.get("leg_indices") or parse_legs(args.get("legs", "all"))
        cal = self.calibration
        on_stand = bool(args.get("on_stand", False))
        why = calibration_refusal(
            lifecycle=self.state.value, torque=self.torque_on, robot_state=self.ctl.state, trunk=self.safety.trunk,
            on_stand=on_stand, legs=legs, disabled_leg=self.ctl.disabled_leg, lost_joints=self.lost_joints,
            running=cal is not None and not cal.finished)
        if why is not None:
            raise CommandRejected(why)
        now = time.time()
        request = CalibrationRequest(
            legs=tuple(legs), swings=int(args.get("swings", DEFAULT_SWINGS)),
            out_dir=args.get("out") or str(default_out_dir(now)), on_stand=on_stand, load=bool(args.get("load", True)),
            support="lifted" if self.safety.lifted else "stand",
            date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now)), hal=self.hal_kind)
        self.calibration = CalibrationRun(request, self.ctl.robot, self.ctl.goals, self.calibration_jobs(),
                                          self._emit, policy=self.guard_policy)
        return {"calibrating": True, "legs": request.leg_names, "swings": request.swings, "out": request.out_dir,
                "support": request.support, "load": request.load}

    def _cmd_calibrate_abort(self, args, rx_ns):
        cal = self.calibration
        if cal is None or cal.finished:
            raise CommandRejected("no calibration is running")
        cal.abort(self.ctl, "calibrate --abort", return_home=True)
        return {"phase": cal.phase.value}

    def _abort_calibration(self, reason: str) -> None:
        """A safety action or the lifecycle leaving ACTIVE ends a moving calibration at once:
        the leg stops where it is, and whatever the controller does next starts from there."""
        cal = self.calibration
        if cal is not None and cal.moving:
            cal.abort(self.ctl, reason)

    def _step_calibration(self, measured) -> None:
        cal = self.calibration
        if cal is not None and not cal.finished:
            may_move = (self.state is Lifecycle.ACTIVE and self.torque_on
                        and self.ctl.state in (RobotState.HOLDING, RobotState.STANDING))
            cal.step(self.ctl, measured, may_move, self._sample_age)

    def calibration_status(self) -> dict | None:
        cal = self.calibration
        return None if cal is None else cal.snapshot()

    def _cmd_inject(self, args, rx_ns):
        if self.inject is None:
            raise CommandRejected("fault injection is off")
        return self.inject(args)

    def _cmd_reset(self, args, rx_ns):
        self.reset()

    def _cmd_shutdown(self, args, rx_ns):
        self.request_shutdown()

    # --- the tick ------------------------------------------------------------------------------
    def step(self, now_ns: int, measured: np.ndarray) -> np.ndarray | None:
        """Goals to write this tick, or None when nothing may be written (inactive, error)."""
        if self._adopt_pending:
            self._adopt_pending = False
            self.ctl.adopt(measured)
        st = self.state
        goals = None
        if st is Lifecycle.ACTIVE:
            self._check_deadman(now_ns)
            goals = self.ctl.step(measured)
        elif st is Lifecycle.STOPPING:
            goals = self._step_stopping(measured)
        if self.calibration is not None:  # writes the moving leg's goals into ctl.goals (= goals)
            self._step_calibration(measured)
        return goals

    def _check_deadman(self, now_ns: int) -> None:
        expires = self._walk_expires_ns
        if expires is not None and now_ns > expires:
            self._walk_expires_ns = None
            if self.ctl.state is RobotState.WALKING:
                self.ctl.stop()  # finish the frame with the feet down, then stand
                self.deadman_stops += 1
                self._emit("deadman_stop", silent_ms=(now_ns - self.last_walk_rx_ns) // 1_000_000)

    def _step_stopping(self, measured: np.ndarray) -> np.ndarray | None:
        ctl = self.ctl
        if ctl.state is RobotState.WALKING:
            ctl.stop()
        elif ctl.state in (RobotState.STANDING, RobotState.STANDING_UP, RobotState.HOLDING):
            ctl.sit()
        elif ctl.state is RobotState.SITTING:
            self._torque(False)  # seated: safe to go limp
            self._enter(Lifecycle.INACTIVE, reason=self.stop_reason or "stopped")
            return None
        return ctl.step(measured)

    def joints_lost(self, ok: np.ndarray, misses: np.ndarray | None = None) -> None:
        """Per tick, from the HAL's sample: a servo that stops answering (or answers again) is
        announced the tick it counts as lost, and while active the safety watch decides: walk on
        five legs or stop safely (sit down, torque off), by [safety] on_servo_lost. One failed
        read is not a loss (a dropped or corrupt reply happens): LOST_AFTER_READS failed reads
        in a row are. misses: the HAL's count of them (JointSample.misses), what counts on a
        bus that reads a stance joint only every few ticks, where a not-ok tick is no failed
        read; without it, every not-ok tick counts as one (docs/design/lifecycle.md)."""
        if misses is not None:
            self._failed_reads = np.asarray(misses)
        else:
            bad = ~np.asarray(ok, dtype=bool)
            self._failed_reads = np.where(bad, self._failed_reads + 1, 0)
        lost = frozenset(int(i) for i in np.flatnonzero(self._failed_reads >= LOST_AFTER_READS))
        if lost == self.lost_joints:
            return
        new, back = lost - self.lost_joints, self.lost_joints - lost
        self.lost_joints = lost
        self._not_lost[:] = True
        self._not_lost[list(lost)] = False
        if new:
            self._emit("servo_lost", joints=sorted(new), lost=sorted(lost))
            if self.state is Lifecycle.ACTIVE:
                self._failed_joints |= new
                self._act(self.safety.servos_failed(sorted(new), "servo lost"))
        if back:
            self._emit("servo_found", joints=sorted(back), lost=sorted(lost))

    def overruns_exceeded(self, count: int) -> None:
        if self.state is Lifecycle.ACTIVE:
            self.safety.actions += 1
            self._emit("safety", action="safe_stop", reason="overrun storm", consecutive=count)
            self._emit("overrun_stop", consecutive=count)
            self.begin_stop("overruns")

    # --- safety watches (scarabd.safety) ----------------------------------------------------------
    def watch(self, sample) -> None:
        """Per tick, before the controller steps: stale data, the lifted robot and the trunk's
        state. O(1)."""
        self._sample_age = sample.age  # a calibration marks the rows its leg was not read afresh
        if self.state is not Lifecycle.ACTIVE:
            return
        safety, ctl = self.safety, self.ctl
        # A lost servo is its own layer (joints_lost); every other joint's age counts, whatever
        # its latest read did: on the Dynamixel bus a read the tick's limit cut short leaves the
        # joint not-ok without counting towards lost, and a joint left that way must still stop
        # the robot once its value is stale_s old (docs/design/lifecycle.md).
        actions = safety.on_ages(sample.age, self._not_lost)
        if actions:
            self._act(actions)
            return
        robot_state = ctl.state
        if not (self.watch_lifted and robot_state in _LIFT_WATCHED):
            safety.reset_stance()
            return
        bend, n = 0.0, 0
        goals, measured, states, on_ground = ctl.goals, sample.position, ctl.leg_states, self._on_ground
        for k in range(6):
            down = on_ground[k] = states[k] in _ON_GROUND
            if down:
                # measured - goal: the trunk's weight bends the femur tip up
                i = 3 * k + FEMUR
                bend += float(measured[i]) - float(goals[i])
                n += 1
        # Only with every active leg down (standing, a body phase, holding): a swinging leg
        # that brushes a bump before its contact check carries weight unseen.
        if n == (6 if ctl.disabled_leg is None else 5):
            actions = safety.on_stance(bend, n)
            if actions:
                self._act(actions)
                return
        # The trunk, while the legs on the ground hold still: a body phase moves their goals,
        # and the servos' lag behind moving goals bends them as a load would.
        if n >= 3 and (robot_state is not RobotState.WALKING or ctl.phase is FramePhase.SWING):
            actions = safety.on_trunk(self.trunk_sensor.read(measured, goals, on_ground))
            if actions:
                self._act(actions)

    def check_health(self, dt: float) -> None:
        """The temperature/load watch on the health arrays as they are now: filled in place by
        the HAL (health_into) or from its health() records (scarabd.safety.health_arrays)."""
        if self.state is Lifecycle.ACTIVE:
            self._act(self.safety.on_health(self.health_temperature, self.health_load, self.health_shutdown, dt))

    def _act(self, actions) -> None:
        if actions:
            self._abort_calibration(f"safety: {actions[0].kind}")
        for a in actions:
            fields = dict(a.fields)
            if a.kind in ("reduce_torque", "restore_torque"):
                fraction = self.safety_config.reduced_torque if a.kind == "reduce_torque" else 1.0
                if self.safety.flipped:
                    fraction = min(fraction, self.safety_config.flipped_torque)
                fields["applied"] = self._set_torque_fraction(a.joint, fraction)
            elif a.kind == "flipped":
                fields["applied"] = self._soften_hold(self.safety_config.flipped_torque)
            self._emit("safety", action=a.kind, ctl_tick=self.ctl.tick, **fields)
            if a.kind == "sit_down":
                self.begin_stop(f"{fields['reason']}: {fields['joint']}")
            elif a.kind == "safe_stop":
                self.begin_stop(fields["reason"])
            elif a.kind == "five_legs":
                try:
                    self.ctl.disable_leg(a.leg)
                except CommandRejected as exc:
                    self.begin_stop(str(exc))
            elif a.kind in ("lifted", "flipped"):
                self.ctl.hold()
            elif a.kind == "tilted":  # on its feet: put them all down and stand, rather than freeze mid-step
                self._walk_expires_ns = None
                self.ctl.stop()
            elif a.kind == "on_belly":
                self.begin_stop("on its belly: no foot reaches below the trunk")
            elif a.kind in ("landed", "level", "righted"):
                self._restore_torque()
                self.ctl.release()

    # --- torque limits (the HAL's limit_torque; the trunk sensor reads bends through them) ----
    def _set_torque_fraction(self, joint: int, fraction: float) -> bool:
        applied = bool(self.limit_torque(joint, fraction)) if self.limit_torque else False
        if applied:
            self.torque_fraction[joint] = fraction
            self.trunk_sensor.set_torque_fraction(joint, fraction)
        return applied

    def _soften_hold(self, fraction: float) -> bool:
        """Every answering servo at most `fraction` of its Torque Limit: a flipped robot is held
        where it lies, softly, so a hand turning it over meets yielding legs and no servo pushes
        against the ground at full current; it still reads its load, to see when it is righted.
        -> whether the HAL applied it."""
        applied = False
        for j in range(18):
            if j not in self.lost_joints and self.torque_fraction[j] > fraction:
                applied |= self._set_torque_fraction(j, fraction)
        return applied

    def _restore_torque(self) -> None:
        """Each servo back to its own fraction: the configured reduction if hot, else all of it."""
        reduced = self.safety.reduced
        for j in range(18):
            target = self.safety_config.reduced_torque if reduced[j] else 1.0
            if self.torque_fraction[j] != target and j not in self.lost_joints:
                self._set_torque_fraction(j, target)

    def safety_state(self) -> dict:
        return self.safety.snapshot()

    # --- introspection --------------------------------------------------------------------------
    def command_state(self, now_ns: int) -> dict:
        v = self.ctl.velocity
        expires = self._walk_expires_ns
        return {
            "velocity": [v.vx, v.vy, v.yaw_rate],
            "deadman_s": None if expires is None else max(0, expires - now_ns) / 1e9,
            "deadman_stops": self.deadman_stops,
        }
