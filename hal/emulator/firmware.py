"""One AX-12A's firmware, emulated: its control table and what it does with an instruction.

Follows shared/reference/dynamixel-ax12.md §1.4-1.5, §2 and §5; the choices where the real
behaviour is unknown are `hal.emulator.bus.UNDOCUMENTED`. Sensor values come from, and motion
registers go to, a `ServoBackend` by the servo's chain index. No I/O, no clock: `now` is given.
"""
from __future__ import annotations

import math

from hal import control_table as ct
from hal.emulator.servo_backend import ServoBackend, ServoCommand, ServoState
from hal.protocol1 import ErrorBit, Instruction, Packet

__all__ = ["EEPROM_WRITE_TIME", "FIRMWARE_LATENCY", "EmulatedServo", "replies_to", "validate_write"]

FIRMWARE_LATENCY = 22e-6  # s, AX-12 READ turnaround with RDT 0 (reference §1.5)
EEPROM_WRITE_TIME = 0.006  # s per EEPROM byte written; the servo is deaf meanwhile


# Registers the motor controller acts on: a write to any of them is forwarded to the backend.
_MOTION_REGISTERS = frozenset(
    ("torque_enable", "cw_compliance_margin", "ccw_compliance_margin", "cw_compliance_slope",
     "ccw_compliance_slope", "goal_position", "moving_speed", "torque_limit", "punch")
)
# plain ints: IntFlag arithmetic is slow enough to matter on the per-reply path
VOLTAGE, ANGLE_LIMIT, OVERHEAT, RANGE, CHECKSUM, OVERLOAD, INSTRUCTION = (int(b) for b in ErrorBit)
_STATE_BITS = VOLTAGE | OVERHEAT | OVERLOAD
_RAM_START = ct.EEPROM_END


class EmulatedServo:
    """Control table and firmware state of one AX-12A in the chain."""

    def __init__(self, index: int, table: bytearray):
        self.index = index
        self.table = table
        self.registered: tuple[int, bytes] | None = None  # pending REG_WRITE (address, data)
        self.latched = 0  # injected error bits, cleared by a non-zero Torque Limit write
        self.missing = False  # unplugged: neither executes nor answers
        self.deaf_until = -math.inf  # busy writing EEPROM

    @property
    def id(self) -> int:
        return self.table[3]

    def get(self, name: str) -> int:
        return ct.get(self.table, name)

    def set(self, name: str, value: int) -> None:
        """Poke a register directly (test set-up), bypassing every firmware check."""
        ct.put(self.table, name, value)

    @property
    def locked(self) -> bool:
        return self.table[47] != 0

    @property
    def baud(self) -> float:
        return 2_000_000 / (self.table[4] + 1)

    @property
    def return_delay(self) -> float:
        return 2e-6 * self.table[5]

    @property
    def wheel_mode(self) -> bool:
        return self.get("cw_angle_limit") == 0 and self.get("ccw_angle_limit") == 0

    def command(self) -> ServoCommand:
        g = self.get
        return ServoCommand(bool(g("torque_enable")), g("goal_position"), g("moving_speed"), g("torque_limit"),
                            g("cw_compliance_margin"), g("ccw_compliance_margin"), g("cw_compliance_slope"),
                            g("ccw_compliance_slope"), g("punch"))

    def state_errors(self, st: ServoState) -> int:
        """The alarm bits this servo's state raises (sensor limits, injected and latched)."""
        t = self.table  # direct indexing: this runs on every reply
        bits = (st.errors & _STATE_BITS) | self.latched
        if not t[12] <= st.voltage <= t[13]:  # min/max voltage limit
            bits |= VOLTAGE
        if st.temperature > t[11]:  # temperature limit
            bits |= OVERHEAT
        return bits

    def shutdown_if(self, bits: int, backend: ServoBackend) -> bool:
        """Alarm shutdown (Torque Limit := 0) if `bits` hit the Shutdown mask; True if it shut down."""
        t = self.table
        if bits & t[18] and (t[34] or t[35]):  # shutdown mask, torque limit
            self.set("torque_limit", 0)
            backend.command(self.index, self.command())
            return True
        return False

    def power_up(self, backend: ServoBackend) -> None:
        """RAM to defaults, holding where it is, torque off, Lock and latched alarms cleared."""
        defaults = ct.factory_image()
        self.table[_RAM_START:] = defaults[_RAM_START:]
        self.set("goal_position", backend.state(self.index).position)  # hold where it is
        self.set("torque_limit", self.get("max_torque"))
        self.registered = None
        self.latched = 0
        self.deaf_until = -math.inf
        backend.command(self.index, self.command())

    def read_table(self, st: ServoState) -> bytearray:
        """The table with the present-value registers (36..46) filled in from the backend."""
        t = self.table
        pos, speed, load = (min(limit, max(0, v)) for v, limit in
                            ((st.position, 1023), (st.speed, 2047), (st.load, 2047)))
        t[36:47] = bytes((pos & 0xFF, pos >> 8, speed & 0xFF, speed >> 8, load & 0xFF, load >> 8,
                          min(255, max(0, st.voltage)), min(255, max(0, st.temperature)),
                          1 if self.registered else 0, t[45], 1 if st.moving else 0))
        return t

    def apply_write(self, address: int, data: bytes, now: float | None, backend: ServoBackend,
                    eeprom_write_time: float) -> None:
        """Write validated `data` at `address`: the motor hears of motion registers, and an
        EEPROM write makes the servo deaf for eeprom_write_time per byte (timed mode)."""
        end = address + len(data)
        self.table[address:end] = data
        names = {r.name for r in ct.registers_in(address, len(data))}
        if "torque_limit" in names and self.get("torque_limit") > 0:
            self.latched = 0  # the host's recovery write: the injected cause counts as fixed
        if names & _MOTION_REGISTERS:
            backend.command(self.index, self.command())
        eeprom_bytes = max(0, min(end, ct.EEPROM_END) - address)
        if eeprom_bytes and now is not None and eeprom_write_time > 0:
            self.deaf_until = now + eeprom_write_time * eeprom_bytes

    def run(self, p: Packet, now: float | None, st: ServoState, backend: ServoBackend,
            eeprom_write_time: float) -> tuple[int, bytes]:
        """Execute one instruction; returns (transient error bits, reply params)."""
        inst, params = p.code, p.params
        if inst == Instruction.PING:
            return 0, b""
        if inst == Instruction.READ:
            if len(params) != 2:
                return INSTRUCTION, b""
            address, length = params
            if length == 0 or address + length > ct.TABLE_SIZE:
                return RANGE, b""
            return 0, bytes(self.read_table(st)[address:address + length])
        if inst in (Instruction.WRITE, Instruction.REG_WRITE):
            if len(params) < 2:
                return INSTRUCTION, b""
            address, data = params[0], params[1:]
            bits = validate_write(self.table, address, data, self.locked)
            if not bits:
                if inst == Instruction.WRITE:
                    self.apply_write(address, data, now, backend, eeprom_write_time)
                else:
                    self.registered = (address, data)
            return bits, b""
        if inst == Instruction.ACTION:
            if self.registered is None:
                return INSTRUCTION, b""
            (address, data), self.registered = self.registered, None
            if validate_write(self.table, address, data, self.locked) == 0:  # table may have changed
                self.apply_write(address, data, now, backend, eeprom_write_time)
            return 0, b""
        if inst == Instruction.RESET:
            return 0, b""  # executed after the reply is built
        return INSTRUCTION, b""

    def __repr__(self) -> str:
        return f"EmulatedServo(index={self.index}, id={self.id}{', missing' if self.missing else ''})"


def validate_write(table: bytes | bytearray, address: int, data: bytes, locked: bool) -> int:
    """Error bits a WRITE of `data` at `address` earns (0 = it may be written)."""
    end = address + len(data)
    if not data or end > ct.TABLE_SIZE:
        return RANGE
    regs = []
    a = address
    while a < end:
        r = ct.register_at(a)
        if r is None or r.address < address or r.end > end or not r.writable:
            return RANGE  # reserved, half a 16-bit register, or read-only
        if r.area is ct.Area.EEPROM and locked:
            return RANGE
        regs.append(r)
        a = r.end
    new = bytearray(table)
    new[address:end] = data
    cw, ccw = ct.get(new, "cw_angle_limit"), ct.get(new, "ccw_angle_limit")
    for r in regs:
        value = ct.get(new, r.name)
        high = ct.moving_speed_high(cw, ccw) if r.name == "moving_speed" else r.high
        if not r.low <= value <= high:
            return RANGE
        if r.name == "lock" and locked and value == 0:
            return RANGE
    if any(r.name == "goal_position" for r in regs) and not (cw == 0 and ccw == 0):
        if not cw <= ct.get(new, "goal_position") <= ccw:
            return ANGLE_LIMIT
    return 0


def replies_to(instruction: int, status_return_level: int) -> bool:
    if instruction == Instruction.PING:
        return True
    if instruction == Instruction.READ:
        return status_return_level >= 1
    return status_return_level >= 2
