"""AX-12A firmware and motor emulation, vectorised over N servos, stepped at 1 kHz.

The public arrays are the servo's control table (RAM area, reference dynamixel-ax12.md 2.2) and
its readouts; a wire-level bus emulator writes and reads them directly. `latch()` takes the
control table into the working registers (before every batch of physics steps), `tick()` runs
one 1 ms interrupt (potentiometer, compliance curve, DC motor line), `settle()` refreshes the
readouts and runs the slow parts (thermal, overload, voltage, alarm shutdown) every 50 ms.
Driven in the load's coordinates (joint angle, velocity, output torque), mapped to the shaft
through a per-servo mount as the real servo is installed.

A plant that can apply the motor line itself (the MuJoCo world: an affine actuator, evaluated
in C at every physics step) runs the firmware half of each tick with `drive()`, takes the
line's coefficients from `motor_line()` and books the torques it applied with `account()`;
that is `tick()` to the last bit, with half the numpy calls per tick.

The tick, the mount and the chosen numbers: docs/design/emulator.md ("The servo model").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gait.robot import Servo
from hal.ax12 import CENTER_TICK, MAX_TICK, RAD_PER_TICK, SPEED_UNIT, quantize_slope

V_REF = 12.0  # V at which the datasheet stall torque and no-load speed are given
AMBIENT = 25.0  # C
THERMAL_RESISTANCE = 8.0  # K/W, winding to ambient
THERMAL_TIME_CONSTANT = 180.0  # s
TEMPERATURE_LIMIT = 70  # C, control table 11 default
OVERLOAD_TIME = 1.0  # s of saturated stall before the overload alarm
STALL_SPEED = 0.05  # rad/s
MOVING_SPEED_EPS = 0.05  # rad/s, the "Moving" flag threshold
SLOW_PERIOD = 0.05  # s between updates of heat, overload and alarms
SPEED_GAIN = 2.0  # speed regulator gain, in units of V_REF/no_load_speed (V per rad/s)

ERR_VOLTAGE = 0x01
ERR_ANGLE_LIMIT = 0x02
ERR_OVERHEAT = 0x04
ERR_RANGE = 0x08
ERR_CHECKSUM = 0x10
ERR_OVERLOAD = 0x20
ERR_INSTRUCTION = 0x40
DEFAULT_ALARM_SHUTDOWN = ERR_OVERHEAT | ERR_OVERLOAD  # 0x24

_SPAN = 2 * MAX_TICK + 1  # integer errors -1023..1023


def compliance_duty(error, cw_margin, ccw_margin, cw_slope, ccw_slope, punch, torque_limit):
    """Signed drive duty (-1..1) of the compliance curve for integer errors goal - present.

    A positive error (present clockwise of the goal) uses the CW margin and slope and drives
    counter-clockwise. Slopes are register values (quantised here). Broadcasts over arrays.
    """
    e = np.asarray(error, dtype=float)
    positive = e > 0
    margin = np.where(positive, cw_margin, ccw_margin)
    slope = np.where(positive, quantize_slope(cw_slope), quantize_slope(ccw_slope))
    tl = np.asarray(torque_limit, dtype=float) / MAX_TICK
    p = np.minimum(punch, torque_limit) / MAX_TICK  # the Torque Limit caps the punch too
    excess = np.abs(e) - margin
    ramp = p + (tl - p) * np.clip(excess / slope, 0.0, 1.0)
    return np.where(excess > 0, ramp, 0.0) * np.sign(e)


@dataclass(frozen=True)
class PositionLoop:
    """The firmware's position loop. `compliance` is the AX-12's: the compliance curve of the
    servo table's margin, slope and punch (`compliance_duty`). `pd` is the proportional-
    derivative loop of the other servo lines (Dynamixel X, Feetech STS): duty = kp per tick of
    error beyond `deadband` ticks, capped by the Torque Limit, minus kd per rad/s of shaft
    speed; the D term acts through the motor line as added electrical damping, unsaturated."""

    kind: str = "compliance"
    kp: float = 0.0  # duty per tick of error (pd)
    kd: float = 0.0  # duty per rad/s of shaft speed (pd)
    deadband: int = 0  # ticks (pd)

    def __post_init__(self):
        if self.kind not in ("compliance", "pd"):
            raise ValueError(f"position loop: kind must be compliance or pd, got {self.kind!r}")
        if self.kind == "pd" and not (self.kp > 0 and self.kd >= 0 and self.deadband >= 0):
            raise ValueError(f"position loop pd: needs kp > 0, kd >= 0, deadband >= 0 "
                             f"(got {self.kp}, {self.kd}, {self.deadband})")

    def duty(self, error, cw_margin, ccw_margin, cw_slope, ccw_slope, punch, torque_limit):
        """Signed duty (-1..1) for integer errors goal - present; broadcasts like compliance_duty."""
        if self.kind == "compliance":
            return compliance_duty(error, cw_margin, ccw_margin, cw_slope, ccw_slope, punch, torque_limit)
        e = np.asarray(error, dtype=float)
        tl = np.asarray(torque_limit, dtype=float) / MAX_TICK
        return np.sign(e) * np.minimum(self.kp * np.maximum(np.abs(e) - self.deadband, 0.0), tl)


AX12_LOOP = PositionLoop()


@dataclass(frozen=True)
class MotorConstants:
    """Output-side DC motor line tau = drive_gain * (d V - back_emf * w), and its current.

    drive_gain = k_t/R from the stall point. back_emf is fitted so that the whole actuator -
    this line plus the gear friction the plant applies (reflected viscous and Coulomb friction
    on the joint) - runs at the datasheet no-load speed; using k_e = V/w_0 on top of that
    friction would halve the no-load speed. torque_constant and resistance give the current.
    """

    drive_gain: float  # N*m per V (= k_t/R)
    back_emf: float  # V*s/rad
    torque_constant: float  # N*m/A at the output shaft
    resistance: float  # ohm

    @classmethod
    def from_servo(cls, servo: Servo, plant_damping: float | None = None, plant_friction: float | None = None):
        damping = servo.reflected_damping if plant_damping is None else plant_damping
        friction = servo.reflected_friction if plant_friction is None else plant_friction
        drive_gain = servo.stall_torque / V_REF
        w0 = servo.no_load_speed
        back_emf = (V_REF - (damping * w0 + friction) / drive_gain) / w0
        if back_emf <= 0:
            raise ValueError(
                f"servo: the gear friction ({damping:g} N*m*s/rad, {friction:g} N*m) alone exceeds the "
                f"stall torque at the no-load speed {w0:g} rad/s; the servo table is inconsistent"
            )
        k_t = servo.torque_constant * servo.gear_ratio
        return cls(drive_gain, back_emf, k_t, k_t / drive_gain)

    @property
    def brake_damping(self) -> float:
        return self.drive_gain * self.back_emf


# Control-table registers kept in one int table (and modifiers in one float table) so the
# firmware can tell in well under a microsecond whether the host wrote anything (latch()).
_INT_REGISTERS = ("torque_enable", "moving_speed", "torque_limit", "cw_margin", "ccw_margin",
                  "cw_slope", "ccw_slope", "punch", "cw_angle_limit", "ccw_angle_limit",
                  "temperature_limit", "alarm_shutdown", "goal_delay")
_FLOAT_REGISTERS = ("voltage", "min_voltage", "max_voltage", "torque_gain", "torque_cap", "encoder_offset",
                    "reading_offset")


def _row(table: str, i: int):
    """A register array that is a row of one of the tables; assigning writes into the row."""

    def get(self):
        return getattr(self, table)[i]

    def set(self, value):
        getattr(self, table)[i][:] = value

    return property(get, set)


class ServoModel:
    """N AX-12A servos: control table arrays, firmware and motor; see the module docstring.

    Control table (writable (n,) int arrays, register units): torque_enable, goal,
    moving_speed (0 = no speed control), torque_limit (0..1023), cw/ccw_margin, cw/ccw_slope
    (register values, quantised by the firmware), punch, cw/ccw_angle_limit,
    temperature_limit (C), alarm_shutdown (error-bit mask), error (bits, see ERR_*).
    Physical (float): voltage (V), min/max_voltage (V), temperature (C).
    Modifiers (float unless noted): torque_gain (factor), torque_cap (N*m), goal_delay (int,
    physics ticks), encoder_offset (rad added to what the sensor reads: the loop and the readout
    both see it, as a horn slipped on its spline), reading_offset (rad added to the reported
    position only: the loop holds the true angle, the host reads it shifted).
    Readouts: present_position (ticks), present_speed (rad/s at the shaft, + = CCW),
    present_load (signed duty), current (A rms), moving (bool), torque (N*m about the joint).
    """

    def __init__(self, servo: Servo, n: int, *, sign=None, offset=None, timestep: float = 0.001,
                 plant_damping: float | None = None, plant_friction: float | None = None,
                 max_delay: float = 1.0, loop: PositionLoop = AX12_LOOP):
        self.servo = servo
        self.loop = loop
        self.n = n
        self.timestep = timestep
        self.motor = MotorConstants.from_servo(servo, plant_damping, plant_friction)
        self.sign = np.ones(n) if sign is None else np.asarray(sign, dtype=float).copy()
        self.offset = np.zeros(n) if offset is None else np.asarray(offset, dtype=float).copy()

        self._ints = np.zeros((len(_INT_REGISTERS), n), dtype=np.int64)
        self._floats = np.zeros((len(_FLOAT_REGISTERS), n))
        self.goal = np.full(n, CENTER_TICK, dtype=np.int64)
        self.error = np.zeros(n, dtype=np.int64)
        self.temperature = np.full(n, AMBIENT)
        self.cw_angle_limit[:] = 0
        self.ccw_angle_limit[:] = MAX_TICK
        self.temperature_limit[:] = TEMPERATURE_LIMIT
        self.alarm_shutdown[:] = DEFAULT_ALARM_SHUTDOWN
        self.voltage[:] = servo.supply_voltage
        self.min_voltage[:] = 6.0
        self.max_voltage[:] = 14.0
        self.torque_gain[:] = 1.0
        self.torque_cap[:] = np.inf
        self._set_ram_defaults()
        # Readouts (refreshed by settle()/sense()).
        self.present_position = np.full(n, CENTER_TICK, dtype=np.int64)
        self.present_speed = np.zeros(n)
        self.present_load = np.zeros(n)
        self.current = np.zeros(n)
        self.moving = np.zeros(n, dtype=bool)

        # Working registers and buffers (no allocation in tick()).
        self._rows = np.arange(n, dtype=np.int64) * _SPAN + MAX_TICK
        self._lut = np.zeros(n * _SPAN)
        self._int_snap = self._float_snap = b""
        self._limit_goals = False
        self._tl_drive = np.zeros(n)  # V at the torque limit, for saturation detection
        self._goal_base = self._rows + CENTER_TICK
        self._pos_gain = np.zeros(n)
        self._pos_bias = np.zeros(n)
        self._read_bias = np.zeros(n)  # the readout's: _pos_bias plus the reading offset
        self._ks = np.zeros(n)
        self._kc = np.zeros(n)
        self._cap = np.full(n, np.inf)
        self._capped = False
        self._speed_ctl = False
        self._w_set = np.full(n, np.inf)
        self._u_ff = np.zeros(n)
        self._kv = SPEED_GAIN * V_REF / servo.no_load_speed
        self._line_epoch = 0  # bumped whenever the motor line's coefficients may have changed
        self._ring_len = int(round(max_delay / timestep)) + 1
        self._ring = np.zeros((self._ring_len, n), dtype=np.int64)
        self._ring_flat = self._ring.reshape(-1)
        self._cols = np.arange(n, dtype=np.int64)
        self._delay = np.zeros(n, dtype=np.int64)
        self._delayed = False
        self._k = 0
        self._f = np.zeros(n)
        self._adc_low, self._adc_high = np.zeros(n), np.full(n, MAX_TICK + 0.5)
        self._pos = np.zeros(n, dtype=np.int64)
        self._idx = np.zeros(n, dtype=np.int64)
        self._ridx = np.zeros(n, dtype=np.int64)
        self._drive = np.zeros(n)  # tick()'s drive buffer
        self._u = self._drive  # drive voltage d*V of the last tick, shaft frame
        self._t1 = np.zeros(n)
        self._t2 = np.zeros(n)
        self._heat = np.zeros(n)  # sum of tau^2 since the last slow update
        self._log = np.zeros((64, n))  # account()'s torques since the last slow update, from row 1
        self._logged = 0
        self._ticks = 0
        self._slow_elapsed = 0.0
        self._out = np.zeros(n)
        self._stall_time = np.zeros(n)
        self.latch()

    torque_enable = _row("_ints", 0)
    moving_speed = _row("_ints", 1)
    torque_limit = _row("_ints", 2)
    cw_margin = _row("_ints", 3)
    ccw_margin = _row("_ints", 4)
    cw_slope = _row("_ints", 5)
    ccw_slope = _row("_ints", 6)
    punch = _row("_ints", 7)
    cw_angle_limit = _row("_ints", 8)
    ccw_angle_limit = _row("_ints", 9)
    temperature_limit = _row("_ints", 10)
    alarm_shutdown = _row("_ints", 11)
    goal_delay = _row("_ints", 12)
    voltage = _row("_floats", 0)
    min_voltage = _row("_floats", 1)
    max_voltage = _row("_floats", 2)
    torque_gain = _row("_floats", 3)
    torque_cap = _row("_floats", 4)
    encoder_offset = _row("_floats", 5)
    reading_offset = _row("_floats", 6)

    def _set_ram_defaults(self) -> None:
        s = self.servo
        self.torque_enable[:] = 0
        self.moving_speed[:] = 0
        self.torque_limit[:] = s.torque_limit
        self.cw_margin[:] = s.compliance_margin
        self.ccw_margin[:] = s.compliance_margin
        self.cw_slope[:] = s.compliance_slope
        self.ccw_slope[:] = s.compliance_slope
        self.punch[:] = s.punch

    # --- lifecycle -------------------------------------------------------------------------
    def power_up(self) -> None:
        """RAM defaults (torque off, compliance and Torque Limit from the servo table), errors
        cleared, temperature back to ambient. Modifiers and EEPROM limits are kept."""
        self._set_ram_defaults()
        self.error[:] = 0
        self.temperature[:] = AMBIENT
        self.current[:] = 0.0
        self._stall_time[:] = 0.0
        self._heat[:] = 0.0
        self._logged = 0
        self._ticks = 0
        self._slow_elapsed = 0.0
        self.latch()
        self.reset_delay_line()

    def reset_delay_line(self) -> None:
        """Fill the goal delay line with the latched goals (no stale goals after a reset)."""
        self._ring[:] = self._goal_base

    def sense(self, q) -> np.ndarray:
        """Quantised present position (ticks) for joint angles q; updates the readout."""
        f = self._f
        np.multiply(q, self._pos_gain, out=f)
        np.add(f, self._read_bias, out=f)
        np.maximum(f, 0.0, out=f)
        np.minimum(f, MAX_TICK + 0.5, out=f)
        np.copyto(self.present_position, f, casting="unsafe")  # floor(x + 0.5) = round
        return self.present_position

    # --- firmware --------------------------------------------------------------------------
    def latch(self) -> None:
        """Control table -> working registers; the world calls it before every batch of ticks."""
        ints, floats = self._ints.tobytes(), self._floats.tobytes()
        if ints != self._int_snap or floats != self._float_snap:
            self._int_snap, self._float_snap = ints, floats
            self._relatch()
        if self._limit_goals:
            goal = np.clip(self.goal, self.cw_angle_limit, self.ccw_angle_limit)
            np.add(self._rows, goal, out=self._goal_base)
        else:
            np.add(self._rows, self.goal, out=self._goal_base)

    def _relatch(self) -> None:
        """Everything derived from registers that change rarely."""
        self._build_lut()
        self._limit_goals = bool((self.cw_angle_limit > 0).any() or (self.ccw_angle_limit < MAX_TICK).any())
        enabled = (self.torque_enable != 0) * self.torque_gain * self.motor.drive_gain
        np.multiply(enabled, self.sign, out=self._ks)
        if self.loop.kd:  # the D term, -kd * V * shaft speed in the drive, is damping on the line
            np.multiply(enabled, self.motor.back_emf + self.loop.kd * self.voltage, out=self._kc)
        else:
            np.multiply(enabled, self.motor.back_emf, out=self._kc)
        self._line_epoch += 1
        np.divide(self.sign, RAD_PER_TICK, out=self._pos_gain)
        self._pos_bias[:] = CENTER_TICK + 0.5 + self.sign * (self.offset + self.encoder_offset) / RAD_PER_TICK
        self._read_bias[:] = self._pos_bias + self.sign * self.reading_offset / RAD_PER_TICK
        self._capped = bool(np.isfinite(self.torque_cap).any())
        self._cap[:] = self.torque_cap
        self._speed_ctl = bool(self.moving_speed.any())
        if self._speed_ctl:
            w_set = np.where(self.moving_speed > 0, self.moving_speed * SPEED_UNIT, np.inf)
            self._w_set[:] = w_set
            self._u_ff[:] = np.where(np.isfinite(w_set), w_set * V_REF / self.servo.no_load_speed, 0.0)
        self._delay[:] = np.clip(self.goal_delay, 0, self._ring_len - 1)
        self._delayed = bool(self._delay.any())

    def _build_lut(self) -> None:
        """Drive voltage d*V for every integer error -1023..1023 of every servo (the position
        loop's curve: the AX-12's compliance curve unless another loop was chosen)."""
        e = np.arange(-MAX_TICK, MAX_TICK + 1)[None, :]
        col = lambda a: np.asarray(a)[:, None]  # noqa: E731
        duty = self.loop.duty(e, col(self.cw_margin), col(self.ccw_margin), col(self.cw_slope),
                              col(self.ccw_slope), col(self.punch), col(self.torque_limit))
        self._lut[:] = (duty * col(self.voltage)).reshape(-1)
        self._tl_drive[:] = self.torque_limit / MAX_TICK * self.voltage

    def tick(self, q, qd, out) -> None:
        """One 1 ms firmware + motor step. q: joint angles (the pot is on the output shaft),
        qd: motor shaft speed in joint coordinates; writes the joint torque into `out`."""
        u, t1 = self.drive(q, qd, self._drive), self._t1
        # Joint frame: tau = sign * (k_t/R) (u - k_e * sign * qd) = ks * u - kc * qd.
        np.multiply(u, self._ks, out=out)
        np.multiply(qd, self._kc, out=t1)
        np.subtract(out, t1, out=out)
        if self._capped:
            np.clip(out, -self._cap, self._cap, out=out)
        self._sum_logged_heat()
        np.multiply(out, out, out=t1)
        np.add(self._heat, t1, out=self._heat)
        self._ticks += 1
        self._out = out

    def drive(self, q, qd, out) -> np.ndarray:
        """The firmware's part of one tick: the potentiometer at joint angles q (10-bit, rounded
        to a tick), the compliance curve of the integer error and, with a Moving Speed set, the
        speed regulator (qd: motor speed, joint coordinates). Writes the drive voltage d*V
        (shaft frame) into `out` and returns it; `motor_line()` makes it a torque."""
        f, pos, idx = self._f, self._pos, self._idx
        # Array operands and an unchecked take: the fewest and cheapest numpy calls (each
        # costs more than its arithmetic at this size); the indices are in range by the clamp.
        np.multiply(q, self._pos_gain, out=f)
        np.add(f, self._pos_bias, out=f)
        np.maximum(f, self._adc_low, out=f)
        np.minimum(f, self._adc_high, out=f)
        pos[...] = f  # 10-bit ADC: round to the nearest tick (f >= 0: truncation is the floor)
        goal_base = self._delayed_goal() if self._delayed else self._goal_base
        np.subtract(goal_base, pos, out=idx)
        self._lut.take(idx, out=out, mode="clip")  # compliance curve of the integer error
        if self._speed_ctl:
            self._limit_speed(qd, out)
        self._u = out
        return out

    def motor_line(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(gain, damping, cap, epoch) of the motor line in joint coordinates, as latched:
        tau = clip(gain * u - damping * qd, -cap, cap) for the drive u of `drive()` (cap inf =
        none). The arrays are live working registers; `epoch` changes whenever they may have
        changed, so a plant copies them only then."""
        return self._ks, self._kc, self._cap, self._line_epoch

    def account(self, torques) -> None:
        """Book the output torques (n, N) a plant applied over n ticks of `drive()`: the
        `torque` readout, and the heat they make (logged here and summed tick by tick at the
        next slow update, exactly as `tick()` sums it)."""
        n = len(torques)
        if n == 0:
            return
        end = self._logged + n
        if end >= len(self._log):
            grown = np.zeros((2 * end, self.n))
            grown[: self._logged + 1] = self._log[: self._logged + 1]
            self._log = grown
        self._log[self._logged + 1 : end + 1] = torques
        self._logged = end
        self._ticks += n
        self._out = torques[-1]

    def _sum_logged_heat(self) -> None:
        """Add the squares of the logged torques to the heat, in tick order (row 0 carries the
        running sum, so the additions happen in the same order as tick()'s)."""
        if self._logged:
            rows = self._log[: self._logged + 1]
            np.multiply(rows[1:], rows[1:], out=rows[1:])
            rows[0] = self._heat
            np.add.reduce(rows, axis=0, out=self._heat)
            self._logged = 0

    def _delayed_goal(self) -> np.ndarray:
        k = self._k % self._ring_len
        self._ring[k] = self._goal_base
        np.subtract(k, self._delay, out=self._ridx)
        np.remainder(self._ridx, self._ring_len, out=self._ridx)
        np.multiply(self._ridx, self.n, out=self._ridx)
        np.add(self._ridx, self._cols, out=self._ridx)
        self._k += 1
        return self._ring_flat.take(self._ridx)

    def _limit_speed(self, qd, u) -> None:
        """Speed regulator: cap |d V| (in u, in place) at feed-forward + P on the speed along
        the drive."""
        t1, t2 = self._t1, self._t2
        np.sign(u, out=t2)  # drive direction, shaft frame
        np.multiply(qd, self.sign, out=t1)
        np.multiply(t1, t2, out=t1)  # speed along the drive direction
        np.subtract(self._w_set, t1, out=t1)
        np.multiply(t1, self._kv, out=t1)
        np.add(t1, self._u_ff, out=t1)
        np.maximum(t1, 0.0, out=t1)
        np.abs(u, out=u)
        np.minimum(u, t1, out=u)
        np.multiply(u, t2, out=u)

    # --- slow dynamics and readouts ----------------------------------------------------------
    def settle(self, elapsed: float, q, qd) -> None:
        """After a batch of ticks lasting `elapsed` s: readouts every call; heat, overload,
        voltage and the alarm shutdown every SLOW_PERIOD (they act over seconds)."""
        self.sense(q)
        np.multiply(qd, self.sign, out=self.present_speed)
        np.divide(self._u, self.voltage, out=self.present_load)
        self._slow_elapsed += elapsed
        if self._slow_elapsed >= SLOW_PERIOD - 1e-12:
            self._slow_update(self._slow_elapsed)
            self._slow_elapsed = 0.0

    def _slow_update(self, elapsed: float) -> None:
        self._sum_logged_heat()
        if self._ticks:
            np.sqrt(self._heat / self._ticks, out=self.current)  # rms torque
            self.current /= self.motor.torque_constant
            self._heat[:] = 0.0
            self._ticks = 0
        steady = AMBIENT + self.current**2 * (self.motor.resistance * THERMAL_RESISTANCE)
        decay = math.exp(-elapsed / THERMAL_TIME_CONSTANT)
        self.temperature[:] = steady + (self.temperature - steady) * decay

        margin = np.minimum(self.cw_margin, self.ccw_margin)
        speed = np.abs(self.present_speed)
        self.moving[:] = (np.abs(self.goal - self.present_position) > margin) | (speed > MOVING_SPEED_EPS)

        at_limit = np.abs(self._u) >= self._tl_drive * (1 - 1e-9)
        saturated = (self.torque_enable != 0) & (self.torque_limit > 0) & at_limit
        stalled = saturated & (speed < STALL_SPEED)
        self._stall_time[:] = np.where(stalled, self._stall_time + elapsed, 0.0)
        bits = np.where((self.voltage < self.min_voltage) | (self.voltage > self.max_voltage), ERR_VOLTAGE, 0)
        bits |= np.where(self.temperature > self.temperature_limit, ERR_OVERHEAT, 0)
        # Overload latches through the shutdown (Torque Limit 0) until the host writes a
        # Torque Limit again and the stall is gone.
        latched = ((self.error & ERR_OVERLOAD) != 0) & ((self.torque_limit == 0) | stalled)
        overloaded = (self._stall_time > OVERLOAD_TIME) | latched
        bits |= np.where(overloaded, ERR_OVERLOAD, 0)
        keep = self.error & ~(ERR_VOLTAGE | ERR_OVERHEAT | ERR_OVERLOAD)
        self.error[:] = keep | bits
        shutdown = (self.error & self.alarm_shutdown) != 0
        if shutdown.any():
            self.torque_limit[shutdown] = 0  # latch() picks it up before the next tick

    @property
    def torque(self) -> np.ndarray:
        """Last output torque about each joint, N*m."""
        return self._out
