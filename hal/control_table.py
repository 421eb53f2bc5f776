"""The AX-12A control table as data (reference §2.1 EEPROM, §2.2 RAM).

Addresses, sizes and defaults from the ROBOTIS e-Manual (ax-12a.md); write ranges from the
original AX-12 manual's "Control Table Data Range and Length for Writing". Multi-byte registers
are little-endian and must be written whole in one packet.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class Area(enum.Enum):
    EEPROM = "eeprom"  # persisted; slow to write; blocked by Lock
    RAM = "ram"  # back to defaults at every power-up


class Access(enum.Enum):
    R = "r"
    RW = "rw"


@dataclass(frozen=True)
class Register:
    address: int
    size: int  # bytes, 1 or 2
    name: str
    area: Area
    access: Access
    default: int | None  # None: set at power-up from the hardware (e.g. Goal = Present Position)
    low: int | None = None  # write range, inclusive; None for read-only registers
    high: int | None = None
    unit: str = ""

    @property
    def end(self) -> int:
        """One past the last address of the register."""
        return self.address + self.size

    @property
    def writable(self) -> bool:
        return self.access is Access.RW

    def in_range(self, value: int) -> bool:
        return self.low is not None and self.high is not None and self.low <= value <= self.high


E, R = Area.EEPROM, Area.RAM
RO, RW = Access.R, Access.RW

MODEL_NUMBER_AX12 = 12  # AX-12, AX-12+ and AX-12A all report 12
FIRMWARE_VERSION = 24  # not documented; a plausible AX-12A value for the emulator

REGISTERS: tuple[Register, ...] = (
    Register(0, 2, "model_number", E, RO, MODEL_NUMBER_AX12),
    Register(2, 1, "firmware_version", E, RO, FIRMWARE_VERSION),
    Register(3, 1, "id", E, RW, 1, 0, 253),
    Register(4, 1, "baud_rate", E, RW, 1, 0, 254, "bps = 2e6/(v+1)"),
    Register(5, 1, "return_delay_time", E, RW, 250, 0, 254, "2 us"),
    Register(6, 2, "cw_angle_limit", E, RW, 0, 0, 1023, "tick"),
    Register(8, 2, "ccw_angle_limit", E, RW, 1023, 0, 1023, "tick"),
    Register(11, 1, "temperature_limit", E, RW, 70, 0, 150, "degC"),
    Register(12, 1, "min_voltage_limit", E, RW, 60, 50, 250, "0.1 V"),
    Register(13, 1, "max_voltage_limit", E, RW, 140, 50, 250, "0.1 V"),
    Register(14, 2, "max_torque", E, RW, 1023, 0, 1023, "0.1 %"),
    Register(16, 1, "status_return_level", E, RW, 2, 0, 2),
    Register(17, 1, "alarm_led", E, RW, 0x24, 0, 127, "error-bit mask"),
    Register(18, 1, "shutdown", E, RW, 0x24, 0, 127, "error-bit mask"),
    # Down/Up Calibration: only in the old AX-12 manual; factory values, read-only
    Register(20, 2, "down_calibration", E, RO, 0),
    Register(22, 2, "up_calibration", E, RO, 0),
    Register(24, 1, "torque_enable", R, RW, 0, 0, 1),
    Register(25, 1, "led", R, RW, 0, 0, 1),
    Register(26, 1, "cw_compliance_margin", R, RW, 1, 0, 254, "tick"),
    Register(27, 1, "ccw_compliance_margin", R, RW, 1, 0, 254, "tick"),
    Register(28, 1, "cw_compliance_slope", R, RW, 32, 1, 254),
    Register(29, 1, "ccw_compliance_slope", R, RW, 32, 1, 254),
    Register(30, 2, "goal_position", R, RW, None, 0, 1023, "tick"),
    # 0..1023 in joint mode, 0..2047 in wheel mode (both angle limits 0): the firmware checks
    # the mode-dependent bound, see moving_speed_high()
    Register(32, 2, "moving_speed", R, RW, 0, 0, 2047, "0.111 rpm"),
    Register(34, 2, "torque_limit", R, RW, None, 0, 1023, "0.1 %"),
    Register(36, 2, "present_position", R, RO, None, unit="tick"),
    Register(38, 2, "present_speed", R, RO, None, unit="0.111 rpm, bit 10 = CW"),
    Register(40, 2, "present_load", R, RO, None, unit="0.1 %, bit 10 = CW"),
    Register(42, 1, "present_voltage", R, RO, None, unit="0.1 V"),
    Register(43, 1, "present_temperature", R, RO, None, unit="degC"),
    Register(44, 1, "registered", R, RO, 0),
    Register(46, 1, "moving", R, RO, 0),
    Register(47, 1, "lock", R, RW, 0, 0, 1),
    # e-Manual says 0x20..0x3FF, the old manual 0..1023; the older, wider range is the write check
    Register(48, 2, "punch", R, RW, 32, 0, 1023),
)

TABLE_SIZE = 50  # addresses 0..49
EEPROM_END = 24  # first RAM address
BY_NAME: dict[str, Register] = {r.name: r for r in REGISTERS}
_BY_ADDRESS: dict[int, Register] = {a: r for r in REGISTERS for a in range(r.address, r.end)}

JOINT_MODE_SPEED_MAX = 1023


def register(name: str) -> Register:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"no AX-12A register named {name!r}") from None


def register_at(address: int) -> Register | None:
    """The register covering `address`, or None for reserved/unknown addresses."""
    return _BY_ADDRESS.get(address)


def registers_in(address: int, length: int) -> list[Register]:
    """Registers overlapping [address, address+length), in address order."""
    seen: list[Register] = []
    for a in range(address, address + length):
        r = _BY_ADDRESS.get(a)
        if r is not None and (not seen or seen[-1] is not r):
            seen.append(r)
    return seen


def moving_speed_high(cw_angle_limit: int, ccw_angle_limit: int) -> int:
    """Upper bound of Moving Speed: wheel mode (both limits 0) allows the direction bit 10."""
    return 2047 if cw_angle_limit == 0 and ccw_angle_limit == 0 else JOINT_MODE_SPEED_MAX


def factory_image() -> bytearray:
    """A TABLE_SIZE-byte image holding every documented default (hardware-set ones as 0)."""
    image = bytearray(TABLE_SIZE)
    for r in REGISTERS:
        value = r.default or 0
        image[r.address:r.end] = value.to_bytes(r.size, "little")
    return image


def get(image: bytes | bytearray, name: str) -> int:
    r = register(name)
    return int.from_bytes(image[r.address:r.end], "little")


def put(image: bytearray, name: str, value: int) -> None:
    r = register(name)
    image[r.address:r.end] = int(value).to_bytes(r.size, "little")
