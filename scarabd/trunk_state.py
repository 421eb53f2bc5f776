"""The trunk's state from the legs alone: standing upright, tilted, flipped or on its belly.

SCARAB has no IMU, but its servos are position-controlled springs: what pushes on a leg bends
each joint away from its goal until the servo's compliance curve pushes back as hard. Through
each leg's Jacobian those torques give the force at each foot; summed over the legs on the
ground, they give the force the legs carry, in the body frame, as a fraction of the robot's
weight (`TrunkReading.support` along body +z, `load` its size, `tilt` its angle to body +z):

  * support +0.8 to +0.95 (the legs' own weight is not modelled): the feet carry the robot
    from below, and the force's direction is where "up" is: the trunk's tilt;
  * -0.3 to -0.7: the ground presses the knees toward the trunk's underside: it lies on its
    back (flipped). A robot at rest on its back lies on three or more knees (or on its trunk,
    and its legs read unloaded), so flipped also needs the third most pressed leg to carry its
    even share of the threshold (`TrunkReading.third_pressed`): a rubber band pulling a hanging
    femur down bends it as the ground pressing that knee would, but on one leg (or two), and
    the lifted robot with it stays unloaded;
  * -0.4 to +0.2: nothing but the legs' own weight bends them: lifted, or lying on its trunk
    (the two read alike; scarabd.safety's `lifted` watch decides then).

The feet's positions (forward kinematics of the measured joints) say whether any foot still
reaches below the belly (`belly_clearance`). `TrunkSensor.read` is arithmetic on floats, O(legs)
per tick; `classify` turns one reading into a `TrunkState`. Measurements: docs/design/trunk-safety.md.
"""
from __future__ import annotations

import math
from dataclasses import astuple, dataclass
from enum import Enum
from typing import NamedTuple

from gait.kinematics import robot_kinematics
from gait.robot import Robot
from hal.ax12 import MAX_TICK, RAD_PER_TICK, quantize_slope

DATASHEET_VOLTAGE = 12.0  # V at which the robot description's stall torque is given
# A robot at rest on its back lies on at least three knees (three points not on a line), or on
# its trunk: flipped needs this many legs pressed, each by at least its even share of the
# threshold (limits.flipped / 6). One or two legs pulled by something else (a rubber band on a
# hanging femur) are not the ground. Measured: docs/design/trunk-safety.md ("A rubber band").
PRESSED_LEGS = 3
TICKS_PER_RAD = 1.0 / RAD_PER_TICK


class TrunkState(str, Enum):
    UPRIGHT = "upright"  # the feet carry the robot, tilt within the limit
    TILTED = "tilted"  # the feet carry the robot, but "up" is more than the limit off body +z
    FLIPPED = "flipped"  # the legs are pressed toward the underside: on its back
    ON_BELLY = "on_belly"  # no foot reaches below the belly: the trunk lies on the ground
    UNLOADED = "unloaded"  # nothing carries the robot through its legs (lifted, or lying on the trunk)


class TrunkReading(NamedTuple):
    support: float  # force the legs on the ground carry along body +z, fraction of the robot's weight
    load: float  # the size of that force (any direction), same unit
    tilt: float  # rad, its angle to body +z: where "up" is, while the feet carry the robot
    belly_clearance: float  # m, belly height above the lowest foot's sole (< 0: no foot below it)
    legs: int  # legs on the ground that were summed
    # the PRESSED_LEGS-th most pressed leg's part of `support` (the third lowest), same unit;
    # +inf with fewer legs summed. None: an even spread, support / legs (a reading made by hand)
    third_pressed: float | None = None

    @property
    def third_leg(self) -> float:
        if self.third_pressed is not None:
            return self.third_pressed
        return self.support / self.legs if self.legs >= PRESSED_LEGS else math.inf

    def as_fields(self) -> dict:
        """What an event reports: rounded plain floats."""
        third = self.third_leg
        return {"support": round(self.support, 3), "load": round(self.load, 3), "tilt_rad": round(self.tilt, 3),
                "belly_clearance_m": round(self.belly_clearance, 4), "legs": self.legs,
                "third_pressed": round(third, 3) if math.isfinite(third) else None}


@dataclass(frozen=True)
class TrunkLimits:
    """Where each state begins (scarabd.safety.SafetyConfig holds the configured values)."""

    supported: float  # load at or above this, from below the belly: the feet carry the robot
    flipped: float  # support at or below this (negative): pressed from the underside
    tilt_rad: float  # tilt past this while carried on the feet: tilted
    belly_m: float  # belly clearance below this: on its belly


def classify(reading: TrunkReading, limits: TrunkLimits) -> TrunkState:
    """The trunk state one reading shows (the watch debounces it over time)."""
    if reading.support <= limits.flipped and reading.third_leg <= limits.flipped / 6:
        return TrunkState.FLIPPED
    if reading.belly_clearance < limits.belly_m:
        return TrunkState.ON_BELLY
    if reading.load >= limits.supported and reading.tilt < math.pi / 2:
        return TrunkState.TILTED if reading.tilt > limits.tilt_rad else TrunkState.UPRIGHT
    return TrunkState.UNLOADED


@dataclass(frozen=True)
class ComplianceCurve:
    """The torque an AX-12 exerts for a position error, from its compliance settings: none
    within the margin, then the punch, ramping to the Torque Limit over the slope. The same
    curve the firmware drives its motor with (reference dynamixel-ax12.md), so a bend reads
    as the torque holding it."""

    margin: float  # ticks
    slope: float  # ticks, as the firmware quantises it
    punch: float  # N*m at the edge of the margin
    limit: float  # N*m at the end of the slope

    @classmethod
    def of(cls, robot: Robot, torque_fraction: float = 1.0) -> "ComplianceCurve":
        s = robot.servo
        stall = s.stall_torque * s.supply_voltage / DATASHEET_VOLTAGE
        limit = s.torque_limit * torque_fraction
        return cls(float(s.compliance_margin), float(quantize_slope(s.compliance_slope)),
                   stall * min(s.punch, limit) / MAX_TICK, stall * limit / MAX_TICK)

    def torque(self, bend: float) -> float:
        """N*m resisting a bend of `bend` rad away from the goal (same sign as the bend).
        TrunkSensor.read computes the same for all 18 joints inline."""
        e = abs(bend) * TICKS_PER_RAD - self.margin
        if e <= 0.0:
            return 0.0
        t = self.punch + (self.limit - self.punch) * min(e / self.slope, 1.0)
        return t if bend > 0 else -t


class TrunkSensor:
    """Reads the trunk's state from the measured and goal joint angles of one tick."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.weight = robot.total_mass * 9.81
        self.curves = [ComplianceCurve.of(robot)] * 18  # per joint (set_torque_fraction)
        self._curves = [astuple(c) for c in self.curves]  # the same as plain tuples, for the tick
        self._tau = [0.0] * 18  # N*m per joint, this tick
        self._legs = tuple((k.a_c, k.a_f, k.a_t, k.yaw, float(k.mount[2])) for k in robot_kinematics(robot))
        self._belly = -robot.body_size[2] / 2  # the trunk's underside, body z
        self._sole = robot.foot_radius  # below a foot's centre
        self._fz = [0.0] * 6  # N along body +z per leg summed, this tick

    def set_torque_fraction(self, joint: int, fraction: float) -> None:
        """A servo's Torque Limit changed: its bends mean other torques."""
        self.curves[joint] = ComplianceCurve.of(self.robot, fraction)
        self._curves[joint] = astuple(self.curves[joint])

    def read(self, measured, goals, on_ground) -> TrunkReading:
        """measured, goals: (18,) rad; on_ground: 6 booleans, the legs to sum (stance, held)."""
        fx = fy = fz = 0.0
        lowest = math.inf
        n = 0
        q, g = measured.tolist(), goals.tolist()  # plain floats: Python's math on them is ~4x faster
        tau, fzs = self._tau, self._fz
        for j, (margin, slope, punch, limit) in enumerate(self._curves):  # ComplianceCurve.torque, inlined
            b = q[j] - g[j]
            e = abs(b) * TICKS_PER_RAD - margin
            if e <= 0.0:
                tau[j] = 0.0
            else:
                t = punch + (limit - punch) * (e / slope if e < slope else 1.0)
                tau[j] = t if b > 0.0 else -t  # + = pushed towards + angle
        for k, (a_c, a_f, a_t, yaw, mount_z) in enumerate(self._legs):
            if not on_ground[k]:
                continue
            i = 3 * k
            c, f, t = q[i], q[i + 1], q[i + 2]
            sf, cf = math.sin(f), math.cos(f)
            sft, cft = math.sin(f + t), math.cos(f + t)
            rho = a_c + a_f * cf + a_t * sft
            # foot (rho, z) Jacobian of (femur, tibia); its determinant is -a_f a_t cos(tibia)
            drho_f, drho_t = -a_f * sf + a_t * cft, a_t * cft
            dz_f, dz_t = a_f * cf + a_t * sft, a_t * sft
            det = drho_f * dz_t - dz_f * drho_t
            if abs(det) < 1e-6 or rho < 1e-3:
                continue  # a straight leg: its bends say nothing about the force
            tau_f, tau_t = tau[i + 1], tau[i + 2]
            f_rho = (tau_f * dz_t - dz_f * tau_t) / det
            f_z = (drho_f * tau_t - drho_t * tau_f) / det
            f_tan = tau[i] / rho
            phi = yaw + c
            cp, sp = math.cos(phi), math.sin(phi)
            fx += f_rho * cp - f_tan * sp
            fy += f_rho * sp + f_tan * cp
            fz += f_z
            fzs[n] = f_z
            z = mount_z + a_f * sf - a_t * cft
            if z < lowest:
                lowest = z
            n += 1
        if n == 0:
            return TrunkReading(0.0, 0.0, 0.0, math.inf, 0, math.inf)
        w, across = self.weight, math.hypot(fx, fy)
        belly_clearance = self._belly - (lowest - self._sole)
        third = sorted(fzs[:n])[PRESSED_LEGS - 1] / w if n >= PRESSED_LEGS else math.inf
        return TrunkReading(fz / w, math.hypot(across, fz) / w, math.atan2(across, fz), belly_clearance, n, third)
