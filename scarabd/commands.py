"""The command protocol `scarab-cmd/1`: envelopes, validation, replies, the retry cache.

Pure logic, no sockets: the daemon's ROUTER hands in the frames it received and sends back the
frames this module builds. Anything a client can send (garbage bytes, wrong multipart shapes,
oversized frames, wrong types, values beyond the robot's limits) ends as a structured error
reply; nothing here raises anything but `CommandError`. Retries are harmless: a request with
the same (client, seq) as that client's last one gets the cached reply and is not executed
again (zguide lazy pirate).

Request and reply shapes: docs/design/protocols.md ("Commands").
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable

import msgpack

SCHEMA = "scarab-cmd/1"
MAX_REQUEST_BYTES = 4096  # a real request is < 200 bytes
MAX_CLIENT_LEN = 64
MAX_SEQ = 2**63 - 1


class Code:
    BAD_FRAME = "bad_frame"  # wrong multipart shape, oversized, not msgpack
    BAD_REQUEST = "bad_request"  # not a map, wrong schema, bad client/seq/cmd/args fields
    UNKNOWN_COMMAND = "unknown_command"
    BAD_ARGS = "bad_args"  # missing, unknown or wrongly typed arguments, unknown names
    OUT_OF_RANGE = "out_of_range"  # beyond the robot's limits
    REJECTED = "rejected"  # valid, but not allowed in the current state
    BUSY = "busy"  # too many commands waiting for the control loop
    TIMEOUT = "timeout"  # the control loop did not answer in time
    INTERNAL = "internal"


class CommandError(Exception):
    def __init__(self, code: str, message: str, seq: int | None = None):
        super().__init__(message)
        self.code, self.message, self.seq = code, message, seq


@dataclass(frozen=True)
class Limits:
    """Largest |value| per velocity axis, for the fastest gait (the controller then scales a
    combined command to the current gait's stride limit)."""

    vx: float  # m/s
    vy: float  # m/s
    yaw_rate: float  # rad/s

    def as_dict(self) -> dict:
        return {"vx": self.vx, "vy": self.vy, "yaw_rate": self.yaw_rate}


@dataclass(frozen=True)
class Rules:
    """What the validator checks names and numbers against."""

    limits: Limits
    gaits: tuple[str, ...]
    modes: tuple[str, ...]
    check_estimator: Callable[[str], None]  # raises ValueError with a message
    fault_injection: bool = False  # `inject` accepted (scarabd --fault-injection)
    faults: tuple[str, ...] = ()  # names `inject` knows (scarabd.fault_injection)


@dataclass(frozen=True)
class Request:
    client: str
    seq: int
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)


# --- argument specs -----------------------------------------------------------------------------

NUMBER, NAME, BOOL = "number", "name", "bool"
REQUIRED = object()

# legs: "all" or "LF,RM"; slot: active | shadow; budget_us: the guard's CPU budget per leg update
# (absent: the daemon's configured `[estimator] budget_us`)
ESTIMATOR_TARGET = (("legs", NAME, "all"), ("slot", NAME, "active"), ("budget_us", NUMBER, None))
ESTIMATOR_SLOTS = ("active", "shadow")
# calibrate: swings per leg, default and range (scarabd.calibration; docs/design/calibration.md):
# 30 = 20 fitted + 10 held out for the levels, about a minute a leg; 10 leaves 3 held out
CALIBRATE_SWINGS, CALIBRATE_SWINGS_RANGE = 30, (10, 200)

COMMANDS: dict[str, tuple[tuple[str, str, Any], ...]] = {
    "status": (),
    "stand": (),
    "sit": (),
    "stop": (),
    "walk": (("vx", NUMBER, 0.0), ("vy", NUMBER, 0.0), ("yaw_rate", NUMBER, 0.0)),
    "gait": (("name", NAME, REQUIRED),),
    "mode": (("name", NAME, REQUIRED),),
    "estimator": (("name", NAME, REQUIRED),) + ESTIMATOR_TARGET,
    # hot swap (scarabd.estimator_slots): a model file into the active or shadow slot
    "estimator_load": (("file", NAME, REQUIRED), ("kind", NAME, "auto")) + ESTIMATOR_TARGET,
    "estimator_promote": (),
    "estimator_drop_shadow": (),
    "estimator_rearm": (("legs", NAME, "all"),),  # legs in fallback retry their model
    "reset": (),  # error -> inactive
    "inject": (("fault", NAME, REQUIRED), ("target", NAME, "all"), ("value", NUMBER, 0.0)),  # tests and drills
    # scarabd.calibration: swings in the air on the robot, the oe model calibrated on them and loaded
    # (swings per leg; out: absolute folder, None = under the daemon's state folder)
    "calibrate": (("legs", NAME, "all"), ("swings", NUMBER, CALIBRATE_SWINGS), ("out", NAME, None),
                  ("on_stand", BOOL, False), ("load", BOOL, True)),
    "calibrate_abort": (),
    "shutdown": (),
}


# --- frames --------------------------------------------------------------------------------------


def split_envelope(frames: list[bytes]) -> tuple[list[bytes], bytes]:
    """ROUTER frames -> (reply envelope, payload).

    Accepted shapes: [identity, b"", payload] (REQ, or a DEALER that mimics it) and
    [identity, payload] (plain DEALER). Otherwise CommandError(bad_frame) is raised; its
    envelope is still usable, via `error_envelope`.
    """
    if len(frames) == 3 and frames[1] == b"" and frames[2] != b"":
        return frames[:2], frames[2]
    if len(frames) == 2 and frames[1] != b"":
        return frames[:1], frames[1]
    raise CommandError(Code.BAD_FRAME, f"expected [b'', request] or [request], got {len(frames) - 1} frame(s)")


def error_envelope(frames: list[bytes]) -> list[bytes]:
    """The envelope to answer a malformed message with: keep the delimiter if it had one."""
    if len(frames) >= 2 and frames[1] == b"":
        return frames[:2]
    return frames[:1]


def decode(payload: bytes) -> Any:
    if len(payload) > MAX_REQUEST_BYTES:
        raise CommandError(Code.BAD_FRAME, f"request of {len(payload)} bytes exceeds {MAX_REQUEST_BYTES}")
    try:
        # strict_map_key: only str/bytes keys; unpackb bounds sizes by the buffer length and
        # rejects trailing data (ExtraData).
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # any malformed input: msgpack raises many types
        raise CommandError(Code.BAD_FRAME, f"not a msgpack message ({type(exc).__name__})") from None


# --- validation ------------------------------------------------------------------------------------


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _describe(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def parse_request(payload: bytes, rules: Rules) -> Request:
    msg = decode(payload)
    if not isinstance(msg, dict):
        raise CommandError(Code.BAD_REQUEST, f"expected a map, got {type(msg).__name__}")
    seq = msg.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= MAX_SEQ:
        raise CommandError(Code.BAD_REQUEST, f"seq: expected an integer in [0, 2^63), got {_describe(seq)}")
    schema = msg.get("schema")
    if schema != SCHEMA:
        raise CommandError(Code.BAD_REQUEST, f"schema: expected {SCHEMA!r}, got {_describe(schema)}", seq)
    client = msg.get("client")
    if not isinstance(client, str) or not 0 < len(client) <= MAX_CLIENT_LEN:
        raise CommandError(Code.BAD_REQUEST, f"client: expected a string of 1-{MAX_CLIENT_LEN} characters, got {_describe(client)}", seq)
    cmd = msg.get("cmd")
    if not isinstance(cmd, str):
        raise CommandError(Code.BAD_REQUEST, f"cmd: expected a string, got {_describe(cmd)}", seq)
    if cmd not in COMMANDS:
        raise CommandError(Code.UNKNOWN_COMMAND, f"unknown command {_describe(cmd)}; commands are {', '.join(COMMANDS)}", seq)
    args = msg.get("args", {})
    if args is None:
        args = {}
    if not isinstance(args, dict):
        raise CommandError(Code.BAD_ARGS, f"args: expected a map, got {type(args).__name__}", seq)
    return Request(client, seq, cmd, _check_args(cmd, args, rules, seq))


def _check_args(cmd: str, args: dict, rules: Rules, seq: int) -> dict:
    spec = COMMANDS[cmd]
    known = {name for name, _, _ in spec}
    unknown = [k for k in args if k not in known]
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise CommandError(Code.BAD_ARGS, f"{cmd}: unknown argument {_describe(unknown[0])}; arguments: {allowed}", seq)
    out = {}
    for name, kind, default in spec:
        if name not in args:
            if default is REQUIRED:
                raise CommandError(Code.BAD_ARGS, f"{cmd}: missing argument {name!r}", seq)
            out[name] = default
            continue
        value = args[name]
        if kind is BOOL:
            if not isinstance(value, bool):
                raise CommandError(Code.BAD_ARGS, f"{cmd}.{name}: expected true or false, got {_describe(value)}", seq)
            out[name] = value
        elif kind is NUMBER:
            if not _is_number(value) or not math.isfinite(value):
                raise CommandError(Code.BAD_ARGS, f"{cmd}.{name}: expected a finite number, got {_describe(value)}", seq)
            out[name] = float(value)
        else:
            if not isinstance(value, str) or not value:
                raise CommandError(Code.BAD_ARGS, f"{cmd}.{name}: expected a non-empty string, got {_describe(value)}", seq)
            out[name] = value
    _check_values(cmd, out, rules, seq)
    return out


def _check_values(cmd: str, args: dict, rules: Rules, seq: int) -> None:
    if cmd == "walk":
        lim = rules.limits.as_dict()
        for axis, value in args.items():
            if abs(value) > lim[axis] * (1 + 1e-9):
                unit = "rad/s" if axis == "yaw_rate" else "m/s"
                raise CommandError(
                    Code.OUT_OF_RANGE,
                    f"walk.{axis}={value:g} {unit} is beyond the robot's limit of +-{lim[axis]:.4g} {unit}",
                    seq,
                )
    elif cmd in ("gait", "mode"):
        options = rules.gaits if cmd == "gait" else rules.modes
        if args["name"] not in options:
            raise CommandError(Code.BAD_ARGS, f"unknown {cmd} {_describe(args['name'])}; choose one of {', '.join(options)}", seq)
    elif cmd == "inject":
        if not rules.fault_injection:
            raise CommandError(Code.REJECTED, "fault injection is off; start scarabd with --fault-injection", seq)
        if args["fault"] not in rules.faults:
            raise CommandError(Code.BAD_ARGS, f"unknown fault {_describe(args['fault'])}; faults: {', '.join(rules.faults)}", seq)
    elif cmd == "estimator":
        try:
            rules.check_estimator(args["name"])
        except ValueError as exc:
            raise CommandError(Code.BAD_ARGS, str(exc), seq) from None
    elif cmd == "calibrate":
        _check_calibrate(args, seq)
    if cmd in ("estimator", "estimator_load"):
        if args["slot"] not in ESTIMATOR_SLOTS:
            raise CommandError(Code.BAD_ARGS, f"{cmd}.slot: expected active or shadow, got {_describe(args['slot'])}", seq)
        if args["budget_us"] is not None and not 10.0 <= args["budget_us"] <= 2000.0:
            raise CommandError(Code.OUT_OF_RANGE, f"{cmd}.budget_us={args['budget_us']:g} is outside 10-2000 us", seq)


def _check_calibrate(args: dict, seq: int) -> None:
    """Legs, swings and the output folder of `calibrate`, before the control loop sees it (the
    folder is looked at here, off the control thread)."""
    from scarabd.calibration import check_out_dir
    from scarabd.estimator_slots import parse_legs

    n = args["swings"]
    lo, hi = CALIBRATE_SWINGS_RANGE
    if n != int(n) or not lo <= n <= hi:
        raise CommandError(Code.OUT_OF_RANGE, f"calibrate.swings={n:g}: expected a whole number of swings per leg, "
                                              f"{lo}-{hi}", seq)
    args["swings"] = int(n)
    try:
        args["leg_indices"] = parse_legs(args["legs"])
    except ValueError as exc:
        raise CommandError(Code.BAD_ARGS, f"calibrate.legs: {exc}", seq) from None
    if args["out"] is not None:
        problem = check_out_dir(args["out"])
        if problem is not None:
            raise CommandError(Code.BAD_ARGS, f"calibrate.out: {problem}", seq)


# --- replies ---------------------------------------------------------------------------------------


def ok_reply(seq: int | None, result: dict | None = None) -> dict:
    return {"schema": SCHEMA, "seq": seq, "ok": True, "result": result or {}}


def error_reply(seq: int | None, code: str, message: str) -> dict:
    return {"schema": SCHEMA, "seq": seq, "ok": False, "error": {"code": code, "message": message}}


def encode(reply: dict) -> bytes:
    return msgpack.packb(reply, use_bin_type=True)


def request(client: str, seq: int, cmd: str, **args) -> bytes:
    """Encode a request (the client side, used by scarabctl and the tests)."""
    return msgpack.packb({"schema": SCHEMA, "client": client, "seq": seq, "cmd": cmd, "args": args})


class ReplyCache:
    """The last reply per client, so a retried (client, seq) is answered, not re-executed.
    Bounded: the least recently seen clients are forgotten first."""

    def __init__(self, max_clients: int = 256):
        self._last: OrderedDict[str, tuple[int, bytes]] = OrderedDict()
        self.max_clients = max_clients

    def get(self, client: str, seq: int) -> bytes | None:
        hit = self._last.get(client)
        if hit is None or hit[0] != seq:
            return None
        self._last.move_to_end(client)
        return hit[1]

    def put(self, client: str, seq: int, reply: bytes) -> None:
        self._last[client] = (seq, reply)
        self._last.move_to_end(client)
        while len(self._last) > self.max_clients:
            self._last.popitem(last=False)

    def __len__(self) -> int:
        return len(self._last)
