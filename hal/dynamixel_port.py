"""One serial port speaking protocol 1.0 through the ROBOTIS dynamixel-sdk: the transactions.

`DynamixelPort` sends one instruction and takes in its status, judged by `classify_reply`:
a per-packet timeout of a few ms instead of the SDK's hard-wired ~34 ms (and capped per read
when the tick's clock asks), a read that blocks in select() instead of busy-polling (frees the
core and the GIL), an echoing adapter tolerated. Used from one thread (the SDK's port "busy"
flag is not a lock; an internal lock only guards against accidents). `DynamixelBus` builds
the servo chain's calls on it.
"""
from __future__ import annotations

import operator
import select
import threading
from typing import Mapping, Sequence

import serial
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hal.dynamixel_reply import Comm, Reply, classify_reply, is_echo
from hal.protocol1 import BROADCAST_ID, MAX_ID, Instruction

__all__ = ["DEFAULT_LATENCY_TIMER_MS", "DriverError", "DynamixelPort", "as_int"]

DEFAULT_LATENCY_TIMER_MS = 1.0  # FTDI with ASYNC_LOW_LATENCY / the udev rule (reference §4.3)
_MAX_FOREIGN_PACKETS = 32


class DriverError(RuntimeError):
    """The port cannot be used (cannot open, unsupported baud); the message says why."""


def as_int(value) -> int | None:
    """value as an int if it is an integer of any kind (numpy too), else None."""
    try:
        return operator.index(value)
    except TypeError:
        return None


class _AX12PortHandler(PortHandler):
    """PortHandler with a sized per-packet timeout and a select()-blocking read."""

    def __init__(self, port_name: str, margin_ms: float):
        super().__init__(port_name)
        self.margin_ms = margin_ms
        self.cap_ms: float | None = None  # this transaction may not wait longer (the tick's clock)

    def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK name)
        # the SDK's version adds 2 x LATENCY_TIMER(16 ms) + 2 ms: ~34 ms per missing servo
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.margin_ms
        if self.cap_ms is not None:
            self.packet_timeout = min(self.packet_timeout, self.cap_ms)

    def readPort(self, length):  # noqa: N802 (SDK name)
        # The SDK polls a non-blocking port in a tight loop; wait for bytes or the deadline.
        fd = getattr(self.ser, "fd", None)
        if fd is not None and self.ser.in_waiting == 0:
            remaining = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
            if remaining > 0:
                select.select([fd], [], [], remaining)
        return self.ser.read(length)


class DynamixelPort:
    """One serial port (a device path, or an emulator's pty) with protocol 1.0 transactions.

    packet_timeout_ms: fixed part of the per-packet timeout; default 2 x latency_timer_ms + 1
                       (3 ms with a 1 ms FTDI latency timer)
    """

    def __init__(self, port: str, *, baud: int = 1_000_000, packet_timeout_ms: float | None = None,
                 latency_timer_ms: float = DEFAULT_LATENCY_TIMER_MS):
        self.port_name = port
        self.baud = baud
        margin = packet_timeout_ms if packet_timeout_ms is not None else 2 * latency_timer_ms + 1.0
        if margin <= 0:
            raise ValueError(f"packet timeout must be > 0 ms, got {margin}")
        self.packet_timeout_ms = margin
        self.low_latency: bool | None = None
        self.low_latency_error = ""
        self.echoes_seen = 0
        self._port = _AX12PortHandler(port, margin)
        self._ph = PacketHandler(1.0)
        self._srl: dict[int, int] = {}  # known Status Return Levels (default assumed 2)
        self._sync: dict[tuple[int, int], GroupSyncWrite] = {}
        self._lock = threading.Lock()
        self._open = False

    # ---- lifecycle -------------------------------------------------------------------------

    def open(self) -> "DynamixelPort":
        try:
            ok = self._port.setBaudRate(self.baud)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"cannot open servo port {self.port_name}: {exc}") from None
        if not ok:
            raise DriverError(f"baud {self.baud} is not one dynamixel-sdk supports")
        self._open = True
        try:  # FTDI: 1 ms latency timer; a pty (emulator) refuses the ioctl
            self._port.ser.set_low_latency_mode(True)
            self.low_latency = True
        except (ValueError, OSError, NotImplementedError, AttributeError) as exc:
            self.low_latency, self.low_latency_error = False, str(exc)
        return self

    def close(self) -> None:
        if self._open:
            self._open = False
            try:
                self._port.closePort()
            except (serial.SerialException, OSError):
                pass

    def __enter__(self) -> "DynamixelPort":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- transactions ----------------------------------------------------------------------

    def _require_open(self) -> None:
        if not self._open:
            raise DriverError(f"servo port {self.port_name} is not open")

    def _transact(self, tx: list[int], read_length: int | None) -> Reply:
        self._require_open()
        with self._lock:
            try:
                rx, result, _ = self._ph.txRxPacket(self._port, tx)
                if result == COMM_SUCCESS and is_echo(rx, tx):
                    # an adapter that echoes TX: the real status, if any, follows the echo
                    self.echoes_seen += 1
                    rx2, result2 = self._next_status(tx[2])
                    if result2 != COMM_RX_TIMEOUT or tx[4] != Instruction.PING:
                        rx, result = rx2, result2
                    # else: a PING status with the voltage bit is byte-identical to the echo
            except (serial.SerialException, OSError) as exc:
                self._port.is_using = False
                return Reply(Comm.FAILED, detail=f"serial error: {exc}")
        return classify_reply(tx, rx, result, read_length)

    def _next_status(self, servo_id: int) -> tuple[list[int] | None, int]:
        # bounded: a line babbling valid packets of other IDs must not keep us here
        for _ in range(_MAX_FOREIGN_PACKETS):
            rx, result = self._ph.rxPacket(self._port)
            if result != COMM_SUCCESS or rx[2] == servo_id:
                return rx, result
        return None, COMM_RX_CORRUPT

    def _send_only(self, tx: list[int]) -> Reply:
        self._require_open()
        with self._lock:
            try:
                result = self._ph.txPacket(self._port, tx)
            except (serial.SerialException, OSError) as exc:
                result = None
                detail = f"serial error: {exc}"
            finally:
                self._port.is_using = False
        if result == COMM_SUCCESS:
            return Reply(Comm.SENT)
        return Reply(Comm.FAILED, detail=detail if result is None else f"dynamixel-sdk result {result}")

    @staticmethod
    def _packet(servo_id: int, instruction: int, params: bytes | Sequence[int] = ()) -> list[int]:
        if not isinstance(servo_id, int) or not 0 <= servo_id <= BROADCAST_ID:
            raise ValueError(f"servo ID must be 0..{MAX_ID} or {BROADCAST_ID}, got {servo_id!r}")
        params = list(params)
        if any(not isinstance(b, int) or not 0 <= b <= 255 for b in params):
            raise ValueError(f"packet parameters must be bytes 0..255: {params}")
        return [0xFF, 0xFF, servo_id, len(params) + 2, int(instruction), *params, 0]

    def ping(self, servo_id: int) -> Reply:
        return self._transact(self._packet(servo_id, Instruction.PING), None)

    def read(self, servo_id: int, address: int, length: int, *, timeout_ms: float | None = None) -> Reply:
        """READ round trip. timeout_ms caps this read's packet timeout (never lengthens it): the
        HAL gives a read started late in a tick only what is left before the tick's limit. A
        reply later than that is flushed before the next packet (the SDK clears the port)."""
        if not 0 <= address <= 255 or not 1 <= length <= 255:
            raise ValueError(f"bad READ address {address} / length {length}")
        if timeout_ms is not None and not timeout_ms > 0:
            raise ValueError(f"READ timeout must be > 0 ms, got {timeout_ms}")
        tx = self._packet(servo_id, Instruction.READ, (address, length))
        if timeout_ms is None:
            return self._transact(tx, length)
        self._port.cap_ms = timeout_ms
        try:
            return self._transact(tx, length)
        finally:
            self._port.cap_ms = None

    def write(self, servo_id: int, address: int, data: bytes | Sequence[int], *, wait_status: bool | None = None) -> Reply:
        """WRITE; waits for the status unless the servo's Status Return Level is < 2."""
        tx = self._packet(servo_id, Instruction.WRITE, [address, *data])
        if wait_status is None:
            wait_status = servo_id != BROADCAST_ID and self._srl.get(servo_id, 2) >= 2
        return self._transact(tx, None) if wait_status else self._send_only(tx)

    def sync_write(self, address: int, length: int, values: Mapping[int, bytes | Sequence[int]]) -> Reply:
        """One broadcast SYNC_WRITE (no reply) of `length` bytes per servo."""
        if not values:
            return Reply(Comm.SENT, detail="nothing to write")
        group = self._sync.get((address, length))
        if group is None:
            group = self._sync[(address, length)] = GroupSyncWrite(self._port, self._ph, address, length)
        group.clearParam()
        for servo_id, data in values.items():
            sid, data = as_int(servo_id), [as_int(b) for b in data]
            if sid is None or not 0 <= sid <= MAX_ID or len(data) != length or any(
                    b is None or not 0 <= b <= 255 for b in data):
                raise ValueError(f"sync write to ID {servo_id!r}: need {length} bytes 0..255, got {data}")
            group.addParam(sid, data)  # exact length: GroupSyncWrite would accept a short list
        self._require_open()
        with self._lock:
            try:
                result = group.txPacket()
            except (serial.SerialException, OSError) as exc:
                self._port.is_using = False
                return Reply(Comm.FAILED, detail=f"serial error: {exc}")
        return Reply(Comm.SENT) if result == COMM_SUCCESS else Reply(Comm.FAILED, detail=f"dynamixel-sdk result {result}")

    def read_pending(self) -> bytes:
        """Whatever bytes wait on the port now (raises the port's serial errors)."""
        n = self._port.getBytesAvailable()
        return bytes(self._port.readPort(n)) if n else b""

    def note_status_return_level(self, servo_id: int, level: int) -> None:
        """The servo's Status Return Level as read: `write` waits for a status only at >= 2."""
        self._srl[servo_id] = level
