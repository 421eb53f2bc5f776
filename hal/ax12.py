"""AX-12A unit conversion, table-driven (in the style of pypot's `dynamixel/conversion.py`).

Ticks live only inside `hal/`; everything these functions return on the SI side is in the
DESIGN section 4 conventions. Every function accepts scalars or numpy arrays and is pure.

Conventions (reference dynamixel-ax12.md section 2.2):
* position: 0..1023 over 300 degrees, tick 512 = joint zero before the per-joint mapping
      ticks = 512 + sign * (angle + offset) / RAD_PER_TICK
  (300/1023 degrees per tick, the pypot convention; 300/1024 would differ by 0.1 %).
* speed and load: bit 10 carries the direction, set = clockwise (decreasing ticks);
  0..1023 = counter-clockwise. Speed unit 0.111 rpm, load unit 1/1023 of the maximum output.
* voltage: 0.1 V per unit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gait.robot import JOINT_NAMES, LEG_NAMES, N_JOINTS, Robot, joint_name


@dataclass(frozen=True)
class Units:
    """The conversion table of one servo model."""

    position_range: float  # rad covered by ticks 0..max_position
    max_position: int
    center: int
    speed_unit: float  # rad/s per speed unit
    max_value: int  # largest magnitude of speed/load/torque-limit values (10 bits)
    direction_bit: int  # bit set in speed/load for clockwise
    voltage_unit: float  # V per unit

    @property
    def rad_per_tick(self) -> float:
        return self.position_range / self.max_position


AX12A = Units(
    position_range=math.radians(300.0),
    max_position=1023,
    center=512,
    speed_unit=0.111 * 2.0 * math.pi / 60.0,  # 0.111 rpm -> rad/s
    max_value=1023,
    direction_bit=1 << 10,
    voltage_unit=0.1,
)

RAD_PER_TICK = AX12A.rad_per_tick
CENTER_TICK = AX12A.center
MAX_TICK = AX12A.max_position
SPEED_UNIT = AX12A.speed_unit
CW_BIT = AX12A.direction_bit


# --- position ---------------------------------------------------------------------------------


def joint_to_ticks(angle, sign=1, offset=0.0):
    """Joint angle (rad) -> goal/present position ticks, rounded and clipped to 0..1023."""
    raw = CENTER_TICK + np.multiply(sign, np.add(angle, offset)) / RAD_PER_TICK
    ticks = np.clip(np.rint(raw), 0, MAX_TICK).astype(np.int64)
    return int(ticks) if ticks.ndim == 0 else ticks


def ticks_to_joint(ticks, sign=1, offset=0.0):
    """Position ticks -> joint angle (rad); the inverse of `joint_to_ticks` up to rounding."""
    angle = np.multiply(sign, np.subtract(ticks, CENTER_TICK) * RAD_PER_TICK) - np.asarray(offset)
    return float(angle) if np.ndim(angle) == 0 else angle


# --- signed 10-bit values with a direction bit (present speed, present load) ---------------


def _to_directional(magnitude_units, negative):
    value = np.clip(np.rint(np.abs(magnitude_units)), 0, AX12A.max_value).astype(np.int64)
    value = np.where(negative & (value > 0), value | CW_BIT, value)
    return int(value) if value.ndim == 0 else value


def _from_directional(value):
    value = np.asarray(value, dtype=np.int64)
    magnitude = value & AX12A.max_value
    return np.where(value & CW_BIT, -magnitude, magnitude)


def speed_to_ticks(speed):
    """Shaft speed (rad/s, + = counter-clockwise) -> Present Speed value (bit 10 = CW)."""
    speed = np.asarray(speed, dtype=float)
    return _to_directional(speed / SPEED_UNIT, speed < 0)


def ticks_to_speed(value):
    """Present Speed value -> shaft speed in rad/s (+ = counter-clockwise)."""
    speed = _from_directional(value) * SPEED_UNIT
    return float(speed) if speed.ndim == 0 else speed


def moving_speed_to_rad_s(value):
    """Moving Speed (joint mode) -> speed set point in rad/s; 0 means no speed control (inf)."""
    value = np.asarray(value, dtype=float)
    speed = np.where(value > 0, value * SPEED_UNIT, np.inf)
    return float(speed) if speed.ndim == 0 else speed


def rad_s_to_moving_speed(speed):
    """Speed set point (rad/s, >= 0) -> Moving Speed value 1..1023 (never 0, which is 'max')."""
    value = np.clip(np.rint(np.abs(np.asarray(speed, dtype=float)) / SPEED_UNIT), 1, AX12A.max_value)
    value = value.astype(np.int64)
    return int(value) if value.ndim == 0 else value


def load_to_ticks(fraction):
    """Signed drive fraction (-1..1, + = counter-clockwise) -> Present Load value (bit 10 = CW)."""
    fraction = np.asarray(fraction, dtype=float)
    return _to_directional(fraction * AX12A.max_value, fraction < 0)


def ticks_to_load(value):
    """Present Load value -> signed fraction of the maximum output (+ = counter-clockwise)."""
    load = _from_directional(value) / AX12A.max_value
    return float(load) if load.ndim == 0 else load


def voltage_to_ticks(volts):
    value = np.clip(np.rint(np.asarray(volts, dtype=float) / AX12A.voltage_unit), 0, 255).astype(np.int64)
    return int(value) if value.ndim == 0 else value


def ticks_to_voltage(value):
    volts = np.asarray(value, dtype=float) * AX12A.voltage_unit
    return float(volts) if volts.ndim == 0 else volts


# --- the robot's joints in canonical order ---------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointMap:
    """Per-joint servo mapping, (18,) arrays in the canonical order.

    Index = leg_index * 3 + joint_index, legs in `LEG_NAMES` order, joints coxa, femur, tibia.
    """

    ids: np.ndarray  # servo IDs
    sign: np.ndarray  # +1/-1
    offset: np.ndarray  # rad
    lower: np.ndarray  # joint limits, rad
    upper: np.ndarray

    @classmethod
    def from_robot(cls, robot: Robot) -> "JointMap":
        joints = [robot.leg(name).joints[j] for name in LEG_NAMES for j in range(len(JOINT_NAMES))]
        return cls(
            ids=np.array([j.servo_id for j in joints], dtype=np.int64),
            sign=np.array([j.sign for j in joints], dtype=float),
            offset=np.array([j.offset for j in joints], dtype=float),
            lower=np.array([j.lower for j in joints], dtype=float),
            upper=np.array([j.upper for j in joints], dtype=float),
        )

    @property
    def size(self) -> int:
        return len(self.ids)

    @staticmethod
    def index(leg: str, joint: str) -> int:
        return LEG_NAMES.index(leg) * len(JOINT_NAMES) + JOINT_NAMES.index(joint)

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(joint_name(j) for j in range(N_JOINTS))

    def to_ticks(self, q) -> np.ndarray:
        return joint_to_ticks(q, self.sign, self.offset)

    def to_joint(self, ticks) -> np.ndarray:
        return ticks_to_joint(ticks, self.sign, self.offset)


# Compliance Slope register -> the value the AX-12A firmware uses (7 steps, e-Manual table).
_SLOPE_BOUNDS = np.array([4, 8, 16, 32, 64, 128])
_SLOPE_USED = np.array([2, 4, 8, 16, 32, 64, 128])


def quantize_slope(raw):
    """Compliance Slope register value(s) 0..254 -> the slope the firmware applies."""
    return _SLOPE_USED[np.searchsorted(_SLOPE_BOUNDS, np.asarray(raw), side="right")]
