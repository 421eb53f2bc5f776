"""What came back for one protocol 1.0 instruction, judged again after the dynamixel-sdk.

Pure and total: `classify_reply` never raises on any input, so a bad reply is a flagged
`Reply`, never an exception.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Sequence

from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS

from hal.protocol1 import ErrorBit, checksum, decode_error

__all__ = ["REFUSAL_BITS", "Comm", "Reply", "classify_reply", "is_echo"]

REFUSAL_BITS = ErrorBit.RANGE | ErrorBit.INSTRUCTION | ErrorBit.CHECKSUM  # servo rejected the packet


class Comm(enum.Enum):
    OK = "ok"  # a well-formed status from the addressed servo
    SENT = "sent"  # no status expected (broadcast, sync write, Status Return Level < 2)
    TIMEOUT = "timeout"  # nothing came back
    CORRUPT = "corrupt"  # something came back, but not a valid status for this request
    FAILED = "failed"  # could not transmit (port busy, TX error)


@dataclass(frozen=True)
class Reply:
    comm: Comm
    error: int = 0  # status error byte (0 unless comm is OK)
    data: bytes = b""  # READ data, exactly the requested length when comm is OK
    detail: str = ""

    @property
    def ok(self) -> bool:
        """The servo answered and accepted the instruction (alarm bits may still be set)."""
        return self.comm in (Comm.OK, Comm.SENT) and not self.error & REFUSAL_BITS

    @property
    def errors(self) -> tuple[str, ...]:
        return decode_error(self.error)


def classify_reply(tx: Sequence[int], rx: Sequence[int] | None, result: int,
                   read_length: int | None = None) -> Reply:
    """Judge what the SDK returned for instruction `tx` (pure; never raises on any input).

    The SDK accepts a packet once header, LENGTH and checksum look right; it does not check
    that the LENGTH fits the request, so a short error status to a READ (or an echo) would make
    its read2ByteTxRx index past the data. Here the reply must be a status from the addressed
    ID, with exactly `read_length` data bytes unless the servo refused the instruction.
    """
    if result == COMM_RX_TIMEOUT:
        return Reply(Comm.TIMEOUT, detail="no status packet")
    if result == COMM_RX_CORRUPT:
        return Reply(Comm.CORRUPT, detail="bad checksum or truncated status")
    if result != COMM_SUCCESS:
        return Reply(Comm.FAILED, detail=f"dynamixel-sdk result {result}")
    try:
        rx = bytes(rx or b"")
        want_id = int(tx[2])
    except (TypeError, ValueError, IndexError):
        return Reply(Comm.CORRUPT, detail="unreadable packet")
    if len(rx) < 6 or rx[:2] != b"\xff\xff":
        return Reply(Comm.CORRUPT, detail=f"short or headerless status: {rx.hex(' ')}")
    servo_id, length, error = rx[2], rx[3], rx[4]
    if servo_id != want_id:
        return Reply(Comm.CORRUPT, detail=f"status from ID {servo_id}, asked ID {want_id}")
    if length < 2 or len(rx) < length + 4:
        return Reply(Comm.CORRUPT, detail=f"status LENGTH {length} does not fit {len(rx)} bytes")
    if rx[length + 3] != checksum(rx[2:length + 3]):
        return Reply(Comm.CORRUPT, detail="status checksum mismatch")
    if error & 0x80:
        return Reply(Comm.CORRUPT, detail=f"error byte {error:#04x} has bit 7 set")
    data = rx[5:length + 3]
    if error & REFUSAL_BITS and not data:
        return Reply(Comm.OK, error, detail="instruction refused: " + ", ".join(decode_error(error)))
    expected = read_length if read_length is not None else 0
    if len(data) != expected:
        return Reply(Comm.CORRUPT, detail=f"status carries {len(data)} data bytes, expected {expected}")
    return Reply(Comm.OK, error, data)


def is_echo(rx: Sequence[int] | None, tx: Sequence[int]) -> bool:
    """rx starts with the instruction tx itself (an adapter that echoes what it sends)."""
    n = tx[3] + 4 if len(tx) > 3 else 0
    return rx is not None and n > 0 and list(rx[:n]) == list(tx[:n])
