"""Replies on the half-duplex wire: when each one occupies it, and what overlapping ones become."""
from __future__ import annotations

from dataclasses import dataclass

from hal.protocol1 import byte_time

__all__ = ["WireReply", "collide"]


@dataclass(frozen=True)
class WireReply:
    start: float  # s after the instruction's last byte
    data: bytes
    baud: float = 1_000_000
    late: bool = False

    @property
    def end(self) -> float:
        return self.start + byte_time(len(self.data), self.baud)


def collide(replies: list[WireReply]) -> list[WireReply]:
    """Merge replies that overlap on the wire into garbled ones (bytewise AND; idle line = 1s)."""
    out: list[WireReply] = []
    for r in sorted(replies, key=lambda r: r.start):
        if out and r.start < out[-1].end:
            prev = out[-1]
            offset = round((r.start - prev.start) * prev.baud / 10)
            merged = bytearray(b"\xff" * max(len(prev.data), offset + len(r.data)))
            merged[:len(prev.data)] = prev.data
            for k, b in enumerate(r.data):
                merged[offset + k] &= b
            out[-1] = WireReply(prev.start, bytes(merged), prev.baud)
        else:
            out.append(r)
    return out
