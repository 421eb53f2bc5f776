"""Fault injection for the emulated AX-12 bus: a spec string, its parser and a seeded injector.

Spec: comma-separated items, each `name`, `name=value` or `name=value@time` / `name@time`, e.g.
`drop=0.01,corrupt=0.01,missing=7,late=0.005,echo,overload=5,brownout@2.0,idreset=3@1.5`.
Reply faults (drop, corrupt, truncate, late, echo) take a probability; servo faults (missing,
overload, overheat, undervolt, idreset) take IDs joined with '+'; `seed=N` makes a run
reproducible. Times are seconds of bus time, the `now` the emulator's host passes in.

Every item and its clearing rule: docs/design/emulator.md ("Faults").
"""
from __future__ import annotations

import enum
import random
from dataclasses import dataclass, field

from hal.protocol1 import MAX_ID

PROBABILITIES = ("drop", "corrupt", "truncate", "late")
SERVO_EVENTS = ("missing", "overload", "overheat", "undervolt", "idreset")
KNOWN = PROBABILITIES + SERVO_EVENTS + ("late_by", "echo", "brownout", "seed")


class FaultSpecError(ValueError):
    """A fault spec that cannot be used; the message names the item and what is wrong."""


class Fate(enum.Enum):
    OK = "ok"
    DROP = "drop"
    CORRUPT = "corrupt"
    TRUNCATE = "truncate"
    LATE = "late"


@dataclass(frozen=True)
class FaultEvent:
    at: float  # bus time, s
    kind: str  # one of SERVO_EVENTS or "brownout"
    servo_id: int | None = None  # None for brownout


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0
    corrupt: float = 0.0
    truncate: float = 0.0
    late: float = 0.0
    late_by: float = 0.02
    echo: float = 0.0
    events: tuple[FaultEvent, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        for name in PROBABILITIES + ("echo",):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise FaultSpecError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if not self.late_by > 0:
            raise FaultSpecError(f"late_by must be > 0 s, got {self.late_by}")
        total = self.drop + self.corrupt + self.truncate + self.late
        if total > 1.0 + 1e-12:
            raise FaultSpecError(f"drop+corrupt+truncate+late = {total:g} exceeds 1")

    @property
    def servo_ids(self) -> set[int]:
        """IDs named by servo events (they must exist on the bus when it starts)."""
        return {e.servo_id for e in self.events if e.servo_id is not None}


def _number(item: str, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {item!r}: {what} must be a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise FaultSpecError(f"fault {item!r}: {what} must be finite, got {text!r}")
    return value


def _probability(item: str, text: str) -> float:
    p = _number(item, text, "probability")
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"fault {item!r}: probability must be in [0, 1], got {text}")
    return p


def _ids(item: str, text: str) -> list[int]:
    out = []
    for part in text.split("+"):
        part = part.strip()
        if not part.isdigit() or not 0 <= int(part) <= MAX_ID:
            raise FaultSpecError(f"fault {item!r}: servo ID must be an integer 0..{MAX_ID}, got {part!r}")
        out.append(int(part))
    return out


def parse_faults(spec: str) -> FaultSpec:
    """Parse a fault spec string (see the module doc); raises FaultSpecError naming the item."""
    if not isinstance(spec, str):
        raise FaultSpecError(f"fault spec must be a string, got {type(spec).__name__}")
    values: dict[str, float] = {}
    events: list[FaultEvent] = []
    seed = 0
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        head, has_at, at_text = item.partition("@")
        name, _, value = head.partition("=")
        name, value = name.strip().lower(), value.strip()
        if name not in KNOWN:
            raise FaultSpecError(f"unknown fault {name!r} in {item!r}; known: {', '.join(KNOWN)}")
        at = 0.0
        if has_at:
            if name not in SERVO_EVENTS and name != "brownout":
                raise FaultSpecError(f"fault {item!r}: only servo events and brownout take '@time'")
            at = _number(item, at_text.strip(), "time")
            if at < 0:
                raise FaultSpecError(f"fault {item!r}: time must be >= 0, got {at_text}")
        has_value = "=" in head
        if name in PROBABILITIES:
            if not has_value:
                raise FaultSpecError(f"fault {item!r} needs a probability, e.g. {name}=0.01")
            values[name] = _probability(item, value)
        elif name == "echo":
            values["echo"] = _probability(item, value) if has_value else 1.0
        elif name == "late_by":
            if not has_value:
                raise FaultSpecError(f"fault {item!r} needs seconds, e.g. late_by=0.02")
            late_by = _number(item, value, "late_by")
            if late_by <= 0:
                raise FaultSpecError(f"fault {item!r}: late_by must be > 0 s")
            values["late_by"] = late_by
        elif name == "seed":
            if not value.lstrip("-").isdigit():
                raise FaultSpecError(f"fault {item!r}: seed must be an integer")
            seed = int(value)
        elif name == "brownout":
            if has_value:
                raise FaultSpecError(f"fault {item!r}: brownout takes a time, not a value: brownout@2.0")
            if not has_at:
                raise FaultSpecError(f"fault {item!r} needs a time: brownout@2.0")
            events.append(FaultEvent(at, "brownout"))
        else:  # servo events
            if not has_value:
                raise FaultSpecError(f"fault {item!r} needs a servo ID, e.g. {name}=7")
            events.extend(FaultEvent(at, name, i) for i in _ids(item, value))
    try:
        events.sort(key=lambda e: (e.at, e.kind, -1 if e.servo_id is None else e.servo_id))
        return FaultSpec(events=tuple(events), seed=seed, **values)
    except FaultSpecError as exc:
        raise FaultSpecError(f"fault spec {spec!r}: {exc}") from None


@dataclass
class FaultInjector:
    """Draws the fate of each reply from a seeded RNG and hands out timed events once."""

    spec: FaultSpec = field(default_factory=FaultSpec)
    rng: random.Random = field(init=False)
    _pending: list[FaultEvent] = field(init=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.spec.seed)
        self._pending = list(self.spec.events)

    @classmethod
    def from_spec(cls, spec: "FaultSpec | str | None") -> "FaultInjector":
        if spec is None:
            return cls()
        return cls(parse_faults(spec) if isinstance(spec, str) else spec)

    @property
    def late_by(self) -> float:
        return self.spec.late_by

    def due(self, now: float) -> list[FaultEvent]:
        """Events whose time has come (each is returned once)."""
        ready = [e for e in self._pending if e.at <= now]
        if ready:
            self._pending = [e for e in self._pending if e.at > now]
        return ready

    def fate(self) -> Fate:
        s = self.spec
        if not (s.drop or s.corrupt or s.truncate or s.late):
            return Fate.OK  # no RNG draw: a fault-free bus stays independent of the seed
        u = self.rng.random()
        for fate, p in ((Fate.DROP, s.drop), (Fate.CORRUPT, s.corrupt), (Fate.TRUNCATE, s.truncate), (Fate.LATE, s.late)):
            if u < p:
                return fate
            u -= p
        return Fate.OK

    def echoes(self) -> bool:
        e = self.spec.echo
        return e >= 1.0 or (e > 0.0 and self.rng.random() < e)

    def corrupt(self, packet: bytes) -> bytes:
        """The same packet with a wrong checksum (the last byte XOR a non-zero mask)."""
        return packet[:-1] + bytes((packet[-1] ^ self.rng.randint(1, 255),))

    def truncate(self, packet: bytes) -> bytes:
        return packet[: self.rng.randint(1, len(packet) - 1)] if len(packet) > 1 else b""
