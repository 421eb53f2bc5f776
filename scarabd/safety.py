"""Safety watches: pure decisions from what the servos and the gait report, no I/O.

Each watch turns observations into `SafetyAction`s; the Supervisor (scarabd.lifecycle) carries
them out and announces each one as a `safety` event (telemetry and a log line) with what it saw.
Watches: temperature / load (reduce torque, then sit down, before the AX-12's own alarm
shutdown), a servo lost or in alarm (walk on five legs or stop), lifted (stop and hold), the
trunk's state read from the legs (scarabd.trunk_state: tilted -> stop walking, flipped -> soft
hold, on its belly -> sit down; back on its feet -> stand again), stale bus data (safe stop). The
overrun storm stop is in the control loop; the estimator fallback is the estimator's own guard.
Per tick the watches do O(1) work and keep nothing past the tick unless an action is returned.

Each watch's rule: docs/design/lifecycle.md ("The safety watches"); the trunk's:
docs/design/trunk-safety.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from gait.robot import JOINT_NAMES, LEG_NAMES, joint_name  # noqa: F401 (joint_name: re-exported)
from scarabd.trunk_state import TrunkLimits, TrunkReading, TrunkState, classify

AX12_SHUTDOWN_C = 70.0  # the servo's own Temperature Limit (control table 11, default)
ON_SERVO_LOST = ("stop", "five_legs")
COOL_MARGIN_C = 5.0  # torque comes back this far below the reduce threshold
FEMUR = JOINT_NAMES.index("femur")
NO_ACTIONS: tuple = ()
# On its feet (tilted or not), a reading stays so until it is this far back past the threshold,
# so a reading hovering at a limit does not restart the count (a Schmitt trigger). None for
# flipped: hanging legs come within 0.07 of its threshold for 0.3 s, which leaves no room.
TILT_HYSTERESIS_RAD = 0.05
SUPPORT_HYSTERESIS = 0.1


def parse_joint(text: str) -> int:
    """'LF.femur' -> its index in the canonical 18-joint order; ValueError naming the choices."""
    leg, _, joint = str(text).partition(".")
    if leg not in LEG_NAMES or joint not in JOINT_NAMES:
        raise ValueError(f"joint {text!r}: expected LEG.JOINT with LEG in {', '.join(LEG_NAMES)} "
                         f"and JOINT in {', '.join(JOINT_NAMES)}, e.g. LF.femur")
    return 3 * LEG_NAMES.index(leg) + JOINT_NAMES.index(joint)


@dataclass(frozen=True)
class SafetyConfig:
    temperature_reduce_c: float = 60.0
    temperature_stop_c: float = 66.0
    reduced_torque: float = 0.6  # fraction of the configured Torque Limit for a hot/overloaded servo
    load_limit: float = 0.9  # |present load| as a fraction of the maximum output
    load_s: float = 2.0
    on_servo_lost: str = "stop"
    lifted_load_rad: float = 0.03  # summed femur bend of the stance legs below this = no weight
    lifted_s: float = 0.2
    landed_s: float = 0.3  # on its feet this long after a lift, flip or tilt: stand again
    stale_s: float = 0.5
    # The trunk's state (scarabd.trunk_state; support = weight the legs carry along body +z, as a
    # fraction of the robot's). Measured: docs/design/trunk-safety.md.
    supported: float = 0.5  # load at or above, from below: the feet carry it (standing 0.8-0.95)
    flipped_support: float = -0.5  # support at or below: on its back (hanging legs: > -0.45 for 0.3 s)
    tilt_limit_rad: float = 0.6  # carried on the feet, "up" this far off body +z: tilted
    belly_clearance_m: float = 0.005  # no foot this far below the belly: on its belly
    flipped_s: float = 0.3  # a flipped or on-its-belly reading this long decides
    tilted_s: float = 0.5  # a tilted reading this long decides (walking: runs of 0.07 s)
    flipped_torque: float = 0.5  # fraction of the Torque Limit holding a flipped robot (0.3 overloads)

    @property
    def trunk_limits(self) -> TrunkLimits:
        return TrunkLimits(self.supported, self.flipped_support, self.tilt_limit_rad, self.belly_clearance_m)

    def check(self) -> "SafetyConfig":
        if not self.temperature_reduce_c < self.temperature_stop_c < AX12_SHUTDOWN_C:
            raise ValueError(f"safety: need temperature_reduce_c < temperature_stop_c < {AX12_SHUTDOWN_C:g} C "
                             f"(the AX-12 shuts itself down there), got {self.temperature_reduce_c:g} "
                             f"and {self.temperature_stop_c:g}")
        if self.on_servo_lost not in ON_SERVO_LOST:
            raise ValueError(f"safety: on_servo_lost {self.on_servo_lost!r}: expected one of {', '.join(ON_SERVO_LOST)}")
        if not 0.0 < self.reduced_torque < 1.0:
            raise ValueError(f"safety: reduced_torque must be in (0, 1), got {self.reduced_torque:g}")
        if not self.flipped_support < 0.0 < self.supported:
            raise ValueError(f"safety: need flipped_support < 0 < supported (fractions of the robot's weight: "
                             f"pressed from its back, carried on its feet), got {self.flipped_support:g} "
                             f"and {self.supported:g}")
        if not 0.0 < self.tilt_limit_rad < math.pi / 2:
            raise ValueError(f"safety: tilt_limit_rad must be in (0, pi/2), got {self.tilt_limit_rad:g}")
        if not 0.0 < self.flipped_torque <= 1.0:
            raise ValueError(f"safety: flipped_torque must be in (0, 1], got {self.flipped_torque:g}")
        return self


@dataclass(frozen=True)
class SafetyAction:
    """kind: reduce_torque, restore_torque, sit_down, five_legs, safe_stop, lifted, landed,
    tilted, level, flipped, righted, on_belly. `fields` is what the watch saw (joint names,
    temperature, load, the trunk reading, ...) for the event."""

    kind: str
    fields: dict = field(default_factory=dict)
    joint: int | None = None
    leg: int | None = None


def health_arrays(health, temperature: np.ndarray, load: np.ndarray, shutdown: np.ndarray) -> None:
    """Fill preallocated (18,) arrays from a HAL's `health()` (objects with .temperature, .load,
    .shutdown; None = not known yet -> NaN)."""
    for j, h in enumerate(health):
        t, l = h.temperature, h.load
        temperature[j] = math.nan if t is None else t
        load[j] = math.nan if l is None else l
        shutdown[j] = bool(h.shutdown)


class SafetyWatch:
    def __init__(self, config: SafetyConfig | None = None, period_s: float = 0.01):
        self.config = (config or SafetyConfig()).check()
        c = self.config
        self.period_s = period_s
        self.reduced = np.zeros(18, dtype=bool)
        self.shut_down = np.zeros(18, dtype=bool)
        self._load_s = np.zeros(18)
        self.sitting_for: str | None = None
        self.disabled_leg: int | None = None
        self.stopped = False  # a safe stop was decided (servo loss, stale data)
        self.lifted = False
        self.flipped = False
        self.tilted = False
        self.on_belly = False
        self._lift_ticks = 0
        self._trunk_seen, self._trunk_ticks = TrunkState.UPRIGHT, 0  # the reading's state, for how long
        limits = c.trunk_limits
        # Where each state's reading ends, given the state the last reading showed (hysteresis).
        self._limits = {state: limits for state in TrunkState}
        self._limits[TrunkState.TILTED] = replace(limits, tilt_rad=limits.tilt_rad - TILT_HYSTERESIS_RAD,
                                                  supported=limits.supported - SUPPORT_HYSTERESIS)
        self._limits[TrunkState.UPRIGHT] = replace(limits, supported=limits.supported - SUPPORT_HYSTERESIS)
        self._flipped_support = self._tilt_seen = 0.0  # the readings that decided flipped, tilted
        self._lifted_after = max(1, round(c.lifted_s / period_s))
        self._landed_after = max(1, round(c.landed_s / period_s))
        self._stale_after = max(1, round(c.stale_s / period_s))
        self._after = {TrunkState.FLIPPED: max(1, round(c.flipped_s / period_s)),
                       TrunkState.ON_BELLY: max(1, round(c.flipped_s / period_s)),
                       TrunkState.TILTED: max(1, round(c.tilted_s / period_s)),
                       TrunkState.UPRIGHT: self._landed_after}
        self.actions = 0
        self._rearms = 0
        self._snap: tuple | None = None  # (version, snapshot): rebuilt only when something changed

    # --- temperature and load (from the HAL's health, a few times a second) -----------------
    def on_health(self, temperature: np.ndarray, load: np.ndarray, shutdown: np.ndarray, dt: float) -> list | tuple:
        c = self.config
        # The usual case, in a few array compares (NaN compares False): nothing hot, heavy,
        # shut down or reduced.
        if not (self.reduced.any() or self._load_s.any() or shutdown.any()
                or (temperature >= c.temperature_reduce_c).any() or (np.abs(load) >= c.load_limit).any()):
            return NO_ACTIONS
        out = []
        hot = np.nan_to_num(temperature, nan=-math.inf)
        heavy = np.abs(np.nan_to_num(load, nan=0.0)) >= c.load_limit
        self._load_s = np.where(heavy, self._load_s + dt, 0.0)
        if self.sitting_for is None and (hot >= c.temperature_stop_c).any():
            j = int(np.argmax(hot))
            self.sitting_for = joint_name(j)
            out.append(SafetyAction("sit_down", {"joint": joint_name(j), "temperature_c": float(hot[j]),
                                                  "threshold_c": c.temperature_stop_c,
                                                  "reason": "temperature"}, joint=j))
        for j in np.flatnonzero(~self.reduced & ((hot >= c.temperature_reduce_c) | (self._load_s >= c.load_s))):
            j = int(j)
            self.reduced[j] = True
            reason = "temperature" if hot[j] >= c.temperature_reduce_c else "load"
            out.append(SafetyAction("reduce_torque", {
                "joint": joint_name(j), "reason": reason, "temperature_c": _num(temperature[j]),
                "load": _num(load[j]), "torque_fraction": c.reduced_torque}, joint=j))
        cool = self.reduced & (hot < c.temperature_reduce_c - COOL_MARGIN_C) & (self._load_s == 0.0)
        for j in np.flatnonzero(cool):
            j = int(j)
            self.reduced[j] = False
            out.append(SafetyAction("restore_torque", {"joint": joint_name(j), "temperature_c": _num(temperature[j])},
                                    joint=j))
        new_shutdown = np.flatnonzero(np.asarray(shutdown, dtype=bool) & ~self.shut_down)
        self.shut_down |= np.asarray(shutdown, dtype=bool)
        self.actions += len(out)
        if new_shutdown.size:
            out.extend(self.servos_failed([int(j) for j in new_shutdown], "alarm shutdown",
                                          {"temperature_c": [_num(temperature[j]) for j in new_shutdown]}))
        return out if out else NO_ACTIONS

    # --- a lost or shut-down servo ----------------------------------------------------------
    def servos_failed(self, joints: list[int], why: str, seen: dict | None = None) -> list:
        """Five legs if configured and only one leg is affected, else a safe stop."""
        legs = sorted({j // 3 for j in joints})
        names = [joint_name(j) for j in joints]
        fields = {"joints": names, "why": why, **(seen or {})}
        if self.disabled_leg is not None:
            legs = [k for k in legs if k != self.disabled_leg]
            if not legs:
                return []  # another joint of the leg already walked around
        if self.config.on_servo_lost == "five_legs" and len(legs) == 1 and self.disabled_leg is None:
            self.disabled_leg = legs[0]
            self.actions += 1
            return [SafetyAction("five_legs", {**fields, "leg": LEG_NAMES[legs[0]]}, leg=legs[0])]
        if self.stopped:
            return []
        self.stopped = True
        self.actions += 1
        reason = "second leg failed" if self.disabled_leg is not None else why
        return [SafetyAction("safe_stop", {**fields, "reason": reason})]

    # --- every tick: lifted, the trunk, stale data --------------------------------------------
    def on_stance(self, bend: float, stance_legs: int) -> tuple:
        """bend: summed femur bend of the legs on the ground (rad, + = carrying weight); called
        while standing, walking or holding. -> a `lifted` action once the legs carried no weight
        for lifted_s (putting it down again is judged by on_trunk)."""
        c = self.config
        if self.lifted or self.flipped:
            return NO_ACTIONS
        light = stance_legs >= 3 and bend < c.lifted_load_rad
        self._lift_ticks = self._lift_ticks + 1 if light else 0
        if self._lift_ticks < self._lifted_after:
            return NO_ACTIONS
        self.lifted, self._lift_ticks = True, 0
        self.actions += 1
        return (SafetyAction("lifted", {"stance_bend_rad": round(bend, 4), "stance_legs": stance_legs,
                                        "threshold_rad": c.lifted_load_rad}),)

    def on_trunk(self, reading: TrunkReading) -> tuple:
        """The trunk's state read from the legs this tick (scarabd.trunk_state), while standing,
        holding, or walking between body phases. A state decides once its readings last its
        time: flipped, on its belly, tilted; back on its feet (upright for landed_s) ends a
        lift, a flip or a tilt. Returns at most one action."""
        state = classify(reading, self._limits[self._trunk_seen])
        if state is self._trunk_seen:
            self._trunk_ticks += 1
        else:
            self._trunk_seen, self._trunk_ticks = state, 1
        if self._trunk_ticks < self._after.get(state, 0) or state is TrunkState.UNLOADED:
            return NO_ACTIONS  # not yet (an unloaded trunk is the lifted watch's to judge)
        c = self.config
        if state is TrunkState.FLIPPED and not self.flipped:
            self.flipped, self.lifted, self.tilted = True, False, False
            self._flipped_support = reading.support
            action = SafetyAction("flipped", {**reading.as_fields(), "threshold": c.flipped_support,
                                              "torque_fraction": c.flipped_torque})
        elif state is TrunkState.ON_BELLY and not (self.on_belly or self.flipped):
            self.on_belly = True
            action = SafetyAction("on_belly", {**reading.as_fields(), "threshold_m": c.belly_clearance_m})
        elif state is TrunkState.TILTED and not (self.tilted or self.flipped or self.lifted):
            self.tilted, self._tilt_seen = True, reading.tilt
            action = SafetyAction("tilted", {**reading.as_fields(), "limit_rad": c.tilt_limit_rad})
        elif state is TrunkState.UPRIGHT and (self.flipped or self.lifted or self.tilted):
            kind = "righted" if self.flipped else "landed" if self.lifted else "level"
            self.flipped = self.lifted = self.tilted = False
            action = SafetyAction(kind, reading.as_fields())
        else:
            return NO_ACTIONS
        self.actions += 1
        return (action,)

    def refusal(self, cmd: str) -> str | None:
        """Why `cmd` (stand or walk) must wait for the robot to be on its feet again, or None.
        Tilted, it stands (its feet on the ground) but does not walk on."""
        if self.flipped:
            return (f"the robot is upside down (its legs are pressed towards its back with "
                    f"{-self._flipped_support:.2f} of its weight): turn it over and set it on its feet; "
                    "it stands again once they carry it")
        if self.lifted:
            return ("the robot's legs carry no weight (lifted, or lying on its back): set it down on its "
                    "feet; it stands again once they carry it")
        if self.tilted and cmd == "walk":
            return (f"the trunk is tilted {self._tilt_seen:.2f} rad, past the {self.config.tilt_limit_rad:g} rad "
                    "limit: walking waits until it is level again (or sit down)")
        return None

    @property
    def trunk(self) -> str:
        """The trunk's state as decided: flipped, on_belly, tilted, lifted or upright."""
        for name in ("flipped", "on_belly", "tilted", "lifted"):
            if getattr(self, name):
                return name
        return "upright"

    def reset_stance(self) -> None:
        self._lift_ticks = 0
        self._trunk_seen, self._trunk_ticks = TrunkState.UPRIGHT, 0

    def on_ages(self, age: np.ndarray, counted: np.ndarray) -> tuple:
        """Stale bus data: a joint that `counted` marks (the supervisor passes every joint but the
        lost ones, which have their own layer), not on the disabled leg, without a fresh value
        for `stale_s`."""
        if self.stopped or np.max(age, where=counted, initial=0) < self._stale_after:
            return NO_ACTIONS
        worst, j = 0, -1
        skip = self.disabled_leg
        for i in range(18):
            a = age[i]
            if a > worst and counted[i] and (skip is None or i // 3 != skip):
                worst, j = a, i
        if worst < self._stale_after:
            return NO_ACTIONS
        self.stopped = True
        self.actions += 1
        return (SafetyAction("safe_stop", {"reason": "stale bus data", "joint": joint_name(j),
                                           "age_ticks": int(worst), "limit_ticks": self._stale_after}),)

    def rearm(self) -> None:
        """Standing up again: stops and sit-downs are decided afresh (a leg taken out of the gait
        stays out, reduced torque stays reduced until the servo cools)."""
        self.stopped = False
        self.sitting_for = None
        self.lifted = self.flipped = self.tilted = self.on_belly = False  # torque was off: nothing known
        self.reset_stance()
        self.shut_down[:] = False  # still shut down -> reported again at the next health read
        self._rearms += 1

    def snapshot(self) -> dict:
        """Plain data for the tick telemetry; the same (never mutated) dict until an action or
        a rearm changes it, so the tick does not rebuild it."""
        version = (self.actions, self._rearms)
        if self._snap is None or self._snap[0] != version:
            self._snap = (version, self._build_snapshot())
        return self._snap[1]

    def _build_snapshot(self) -> dict:
        return {
            "actions": self.actions,
            "reduced": [joint_name(int(j)) for j in np.flatnonzero(self.reduced)],
            "disabled_leg": None if self.disabled_leg is None else LEG_NAMES[self.disabled_leg],
            "lifted": self.lifted,
            "trunk": self.trunk,
            "sitting_for": self.sitting_for,
        }


def _num(v) -> float | None:
    v = float(v)
    return None if math.isnan(v) else round(v, 3)
