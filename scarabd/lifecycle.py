"""The daemon's lifecycle and safety rules around the pure Controller.

    UNCONFIGURED --configure--> INACTIVE (torque off, sitting)
    INACTIVE --stand--> ACTIVE (torque on; standing up, standing, walking)
    ACTIVE --sit | shutdown | too many overruns--> STOPPING (stop walking, sit down, torque off)
    STOPPING --seated--> INACTIVE
    any --fault--> ERROR (nothing written; servos hold their last goal) --reset--> INACTIVE

After a restart the daemon comes up INACTIVE: walking always needs an explicit `stand`
(reference 2.3). Torque is only ever turned off from a seated pose, never while standing.

`Supervisor` is owned by the control thread. Its only side effects go through the injected
`torque` callable and the `emit` event sink, so it is stepped in tests without a thread.
"""
from __future__ import annotations

from enum import Enum
from typing import Any, Callable

import numpy as np

from gait.controller import CommandRejected, Controller, RobotState


class Lifecycle(str, Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    STOPPING = "stopping"
    ERROR = "error"


LOST_AFTER_TICKS = 3  # as the Dynamixel HAL marks a servo lost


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
        self._walk_expires_ns: int | None = None
        self.deadman_stops = 0
        self.last_walk_rx_ns: int | None = None
        self.lost_joints: frozenset[int] = frozenset()
        self._bad_ticks = np.zeros(18, dtype=np.int32)
        # Set by the daemon when started with --fault-injection: args -> result (control thread).
        self.inject: Callable[[dict], dict] | None = None

    # --- transitions -----------------------------------------------------------------------
    def _torque(self, enabled: bool) -> None:
        self._set_torque(enabled)
        self.torque_on = enabled
        self._emit("torque", enabled=enabled)

    def _enter(self, state: Lifecycle, **why) -> None:
        old, self.state = self.state, state
        self._emit("lifecycle", old=old.value, new=state.value, **why)

    def configure(self) -> None:
        if self.state is not Lifecycle.UNCONFIGURED:
            return
        self._torque(False)
        self._enter(Lifecycle.INACTIVE)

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
        if self.shutdown_requested and cmd in ("stand", "walk"):
            raise CommandRejected("the daemon is shutting down")
        return handler(args, rx_ns) or {}

    def _require(self, *states: Lifecycle) -> None:
        if self.state not in states:
            extra = f" ({self.error}); send reset" if self.state is Lifecycle.ERROR else ""
            raise CommandRejected(f"not allowed while {self.state.value}{extra}")

    def _cmd_stand(self, args, rx_ns):
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE)
        if self.state is Lifecycle.INACTIVE:
            self._torque(True)
            self._enter(Lifecycle.ACTIVE, reason="stand")
        self.ctl.stand()

    def _cmd_sit(self, args, rx_ns):
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.STOPPING)
        self.begin_stop("sit")

    def _cmd_walk(self, args, rx_ns):
        if self.state is Lifecycle.INACTIVE:
            raise CommandRejected("cannot walk while inactive (seated, torque off); stand up first")
        self._require(Lifecycle.ACTIVE)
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
        # args["estimator"] is built off the control thread (it may load a model file).
        self.ctl.set_estimator(args["estimator"])
        return {"estimator": args["name"]}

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
        st = self.state
        if st is Lifecycle.ACTIVE:
            self._check_deadman(now_ns)
            return self.ctl.step(measured)
        if st is Lifecycle.STOPPING:
            return self._step_stopping(measured)
        return None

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
        elif ctl.state in (RobotState.STANDING, RobotState.STANDING_UP):
            ctl.sit()
        elif ctl.state is RobotState.SITTING:
            self._torque(False)  # seated: safe to go limp
            self._enter(Lifecycle.INACTIVE, reason=self.stop_reason or "stopped")
            return None
        return ctl.step(measured)

    def joints_lost(self, ok: np.ndarray) -> None:
        """Per tick, from the HAL's sample: a servo that stops answering (or answers again) is
        announced the tick it counts as lost, and while active the robot stops safely (sits down,
        torque off) - walking on five legs is a later layer. One failed read is not a loss (a
        dropped or corrupt reply happens): LOST_AFTER_TICKS failed ticks in a row are."""
        bad = ~np.asarray(ok, dtype=bool)
        self._bad_ticks = np.where(bad, self._bad_ticks + 1, 0)
        lost = frozenset(int(i) for i in np.flatnonzero(self._bad_ticks >= LOST_AFTER_TICKS))
        if lost == self.lost_joints:
            return
        new, back = lost - self.lost_joints, self.lost_joints - lost
        self.lost_joints = lost
        if new:
            self._emit("servo_lost", joints=sorted(new), lost=sorted(lost))
            if self.state is Lifecycle.ACTIVE:
                self.begin_stop("servo lost")
        if back:
            self._emit("servo_found", joints=sorted(back), lost=sorted(lost))

    def overruns_exceeded(self, count: int) -> None:
        if self.state is Lifecycle.ACTIVE:
            self._emit("overrun_stop", consecutive=count)
            self.begin_stop("overruns")

    # --- introspection --------------------------------------------------------------------------
    def command_state(self, now_ns: int) -> dict:
        v = self.ctl.velocity
        expires = self._walk_expires_ns
        return {
            "velocity": [v.vx, v.vy, v.yaw_rate],
            "deadman_s": None if expires is None else max(0, expires - now_ns) / 1e9,
            "deadman_stops": self.deadman_stops,
        }
