"""The telemetry recorder: scarabd's PUB telemetry -> an MCAP file (JSON messages, JSON Schema).

A separate process (`scarabctl record` spawns it; `python -m scarabd.recorder` runs it
directly), so recording never shares a GIL or a socket with the daemon and cannot slow the
control loop; a recorder that falls behind loses messages, and every hole in the tick sequence
is counted and written as a `gap` message. Chunks are flushed and fsync'ed every
`flush_interval` seconds, so a killed recorder loses at most the chunk in progress. Beside the
telemetry's own channels it writes, unless --no-foxglove, each tick in Foxglove's well-known
schemas (/tf, /scene, /pose, /joints, /robot_description: scarabd.foxglove_frames, the live
view's messages), as JSON with their JSON Schemas: no Foxglove SDK here.

Crash safety, channels and timestamps: docs/design/recorder.md.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from scarabd.cliutil import UserError, check_output_path
from scarabd.client import CURVE_NO_REPLY_HINT, NO_REPLY_HINT
from scarabd.telemetry import SCHEMA, TOPIC_EVENT, TOPIC_STATE, TOPIC_STATUS, TOPIC_TICK, TOPICS, json_safe

DEFAULT_TOPICS = (TOPIC_TICK, TOPIC_STATUS, TOPIC_EVENT)  # `state` repeats every 10th tick
RECORDER_CHANNEL = "/scarab/recorder"
RECORDING_METADATA = "scarab-recording"
FLUSH_INTERVAL_S = 1.0
CHUNK_SIZE = 1 << 20  # at ~3 KB per tick JSON the 1 s flush closes chunks well before this
RCVHWM = 100_000  # messages queued in the recorder (~15 min of ticks) before zmq drops any


def channel_topic(topic: str) -> str:
    return f"/scarab/{topic}"


# --- JSON Schemas (what Foxglove and PlotJuggler use to list the fields) ----------------------

_NUM = {"type": ["number", "null"]}  # non-finite floats are recorded as null
_INT = {"type": ["integer", "null"]}
_STR = {"type": ["string", "null"]}
_BOOL = {"type": ["boolean", "null"]}


def _vec(item: dict, n: int | None = 3, what: str = "") -> dict:
    v: dict = {"type": ["array", "null"], "items": item}
    if n is not None:
        v["minItems"] = v["maxItems"] = n
    if what:
        v["description"] = what
    return v


def _obj(props: dict, what: str = "") -> dict:
    o = {"type": ["object", "null"], "properties": props}  # schema 1 only adds keys: allow extras
    if what:
        o["description"] = what
    return o


_LEG = _obj({
    "state": _STR,
    "contact": {**_BOOL, "description": "the estimator's contact decision (not ground truth)"},
    "measured": _vec(_NUM, what="joint positions read this tick, rad (coxa, femur, tibia)"),
    "age": _vec(_INT, what="ticks since each joint was read (0 = fresh)"),
    "ok": _vec(_BOOL, what="false for a lost servo"),
    "goal": _vec(_NUM, what="goal positions sent this tick, rad"),
    "expected": _vec(_NUM, what="the estimator's free-motion expectation, rad"),
    "error": _vec(_NUM, what="measured - expected, rad"),
})

_TICK_SCHEMA = _obj({
    "schema": {"const": SCHEMA},
    "type": {"const": "tick"},
    "t": {**_NUM, "description": "s since the daemon started"},
    "t_mono_ns": _INT,
    "tick": {**_INT, "description": "control tick number (consecutive; a hole is a lost message)"},
    "hal_time": _NUM,
    "lifecycle": _STR,
    "torque": _BOOL,
    "robot": _obj({k: _STR for k in ("state", "gait", "mode", "swing", "phase", "estimator")}
                  | {"frame": _INT, "ctl_tick": _INT, "swings": _INT}),
    "command": _obj({"velocity": _vec(_NUM, what="vx m/s, vy m/s, yaw rate rad/s"), "deadman_s": _NUM}),
    "legs": _obj({name: _LEG for name in ("LF", "LM", "LR", "RF", "RM", "RR")}),
    "stale": _INT,
    "lost": _INT,
    "contact": _vec(_BOOL, 6, "estimator contact per leg LF LM LR RF RM RR"),
    "pose": _obj({"source": _STR, "position": _vec(_NUM, what="m"), "yaw": _NUM, "tilt": _NUM}),
    "estimator": _obj({"name": _STR, "active": _obj({}), "fallback": _obj({}), "shadow": _obj({})},
                      "active estimator per leg, fallbacks, shadow estimator"),
    "safety": _obj({}, "what the safety layers did"),
    "loop": _obj({
        "period_us": _NUM, "late_us": _NUM, "overruns": _INT, "skipped": _INT, "fifo": _BOOL,
        "control_cpu_us": _NUM,
        "phase_us": _obj({k: _NUM for k in ("read", "control", "write", "world")}),
    }),
}, "one control tick of scarabd (scarab-telemetry/1)")

_STATUS_SCHEMA = _obj({
    "schema": {"const": SCHEMA}, "type": {"const": "status"}, "t": _NUM, "version": _STR, "pid": _INT,
    "hal": _STR, "lifecycle": _STR, "torque": _BOOL, "error": _STR, "shutting_down": _BOOL,
    "robot": _obj({}), "command": _obj({}), "pose": _obj({}), "realtime": _obj({}),
    "loop": _obj({"ticks": _INT, "overruns": _INT, "skipped": _INT, "max_consecutive_overruns": _INT,
                  "last_second": _obj({})}),
    "counters": _obj({}), "limits": _obj({}),
}, "scarabd status, once a second (scarab-telemetry/1)")

_EVENT_SCHEMA = _obj({
    "schema": {"const": SCHEMA}, "type": {"const": "event"}, "t": _NUM,
    "event": {**_STR, "description": "lifecycle, realtime, overrun, deadman_stop, fault, exit, ..."},
}, "a scarabd event; other keys depend on the event (scarab-telemetry/1)")

_RECORDER_SCHEMA = _obj({
    "type": {"enum": ["start", "gap", "stop"]}, "t": _NUM,
    "after_tick": {**_INT, "description": "gap: the last tick received before the hole"},
    "missing": {**_INT, "description": "gap: ticks absent from the recording"},
    "ticks": _INT, "missing_total": _INT, "gaps": _INT,
}, "the recorder's own notes: start, tick gaps, stop")

SCHEMAS = {TOPIC_TICK: _TICK_SCHEMA, TOPIC_STATE: _TICK_SCHEMA, TOPIC_STATUS: _STATUS_SCHEMA,
           TOPIC_EVENT: _EVENT_SCHEMA}


def schema_document(topic_schema: dict, title: str) -> bytes:
    doc = {"$schema": "http://json-schema.org/draft-07/schema#", "title": title, **topic_schema}
    doc["type"] = "object"  # the message itself is never null
    return json.dumps(doc, separators=(",", ":")).encode()


# --- pure parts -------------------------------------------------------------------------------


def encode_json(msg: dict) -> bytes:
    try:  # almost every message is plain JSON already: the sanitising walk halves the speed
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):  # NaN/inf or bytes somewhere
        return json.dumps(json_safe(msg), separators=(",", ":"), allow_nan=False).encode()


class TickSequence:
    """Watches tick numbers for holes. A tick number lower than the last one means the daemon
    restarted: a new run starts (not a gap); repeats are ignored."""

    def __init__(self):
        self.first: int | None = None
        self.last: int | None = None
        self.count = 0
        self.missing = 0
        self.gaps: list[tuple[int, int]] = []  # (last tick before the hole, ticks missing)
        self.restarts = 0
        self.repeats = 0

    def see(self, tick: int) -> int:
        """Record one tick; returns how many ticks were missing right before it."""
        if self.last is None:
            self.first = self.last = tick
            self.count = 1
            return 0
        if tick == self.last:
            self.repeats += 1
            return 0
        if tick < self.last:
            self.restarts += 1
            self.last = tick
            self.count += 1
            return 0
        hole = tick - self.last - 1
        if hole:
            self.gaps.append((self.last, hole))
            self.missing += hole
        self.last = tick
        self.count += 1
        return hole


# --- the MCAP file ------------------------------------------------------------------------------


class FoxgloveChannels:
    """What the recorder needs for the Foxglove channels: one robot's tick conversion
    (scarabd.foxglove_frames) and its URDF (gait.urdf), for `--robot` (default: SCARAB's)."""

    def __init__(self, robot):
        from gait.urdf import robot_urdf
        from scarabd.foxglove_frames import FoxgloveFrames

        self.frames = FoxgloveFrames(robot)
        self.urdf = robot_urdf(robot)

    @classmethod
    def load(cls, robot_path: str | None = None) -> "FoxgloveChannels":
        """RobotConfigError (a ValueError) or OSError for a bad robot file."""
        from gait.robot import load_robot

        return cls(load_robot(robot_path))


class McapRecording:
    """An MCAP file being written: one JSON channel per topic, chunks flushed regularly; with
    `foxglove`, also the Foxglove channels (CHANNELS of scarabd.foxglove_frames and
    /robot_description), each with its well-known schema's name and JSON Schema."""

    def __init__(self, path: Path, topics, *, chunk_size: int = CHUNK_SIZE,
                 flush_interval: float = FLUSH_INTERVAL_S, overwrite: bool = False, clock=time.monotonic,
                 foxglove: FoxgloveChannels | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = path
        self._clock = clock
        self.flush_interval = flush_interval
        self._f = open(path, "wb" if overwrite else "xb")  # "x": the caller checked, this closes the race
        self.writer = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="scarabd-recorder")
        self.channels: dict[str, int] = {}
        for topic in topics:
            sid = self.writer.register_schema(f"scarab.{topic}", "jsonschema",
                                              schema_document(SCHEMAS[topic], f"scarab {topic}"))
            self.channels[topic] = self.writer.register_channel(channel_topic(topic), "json", sid)
        sid = self.writer.register_schema("scarab.recorder", "jsonschema",
                                          schema_document(_RECORDER_SCHEMA, "scarab recorder"))
        self._note_channel = self.writer.register_channel(RECORDER_CHANNEL, "json", sid)
        self.counts = {topic: 0 for topic in topics}
        self.foxglove_channels: dict[str, int] = {}
        if foxglove is not None:
            from scarabd import foxglove_frames as fx

            schema_ids = {name: self.writer.register_schema(name, "jsonschema", json.dumps(
                fx.JSON_SCHEMAS[name], separators=(",", ":")).encode()) for name in fx.JSON_SCHEMAS}
            for topic, name in {**fx.CHANNELS, fx.TOPIC_ROBOT_DESCRIPTION: fx.SCHEMA_STRING}.items():
                self.foxglove_channels[topic] = self.writer.register_channel(topic, "json", schema_ids[name])
                self.counts[topic] = 0
        self._last_flush = clock()
        self._last_log_time = 0

    def add(self, topic: str, msg: dict, sequence: int = 0) -> None:
        t = msg.get("t")
        if isinstance(t, (int, float)) and t == t and abs(t) < 1e9:
            self._last_log_time = max(0, int(round(t * 1e9)))
        self.writer.add_message(self.channels[topic], self._last_log_time, encode_json(msg),
                                self._last_log_time, sequence)
        self.counts[topic] += 1

    def add_foxglove(self, topic: str, msg: dict, sequence: int = 0) -> None:
        """A Foxglove channel's message, at the log time of the telemetry message last added."""
        from scarabd.foxglove_frames import encode

        self.writer.add_message(self.foxglove_channels[topic], self._last_log_time, encode(topic, msg),
                                self._last_log_time, sequence)
        self.counts[topic] += 1

    @property
    def log_time(self) -> int:
        """ns: the log time of the telemetry message last added (what its Foxglove messages carry)."""
        return self._last_log_time

    def note(self, kind: str, **fields) -> None:
        msg = {"type": kind, "t": self._last_log_time / 1e9, **fields}
        self.writer.add_message(self._note_channel, self._last_log_time, encode_json(msg), self._last_log_time)

    def maybe_flush(self) -> None:
        if self._clock() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and put it on disk (what a kill -9 cannot take back)."""
        self.writer.flush()
        os.fsync(self._f.fileno())
        self._last_flush = self._clock()

    def finish(self, metadata: dict[str, str]) -> None:
        self.writer.add_metadata(RECORDING_METADATA, {k: str(v) for k, v in metadata.items()})
        self.writer.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()


# --- the process ------------------------------------------------------------------------------


class Stop:
    """Set by SIGINT/SIGTERM; the loop polls it between messages."""

    def __init__(self):
        self.reason: str | None = None

    def __call__(self, signum, frame) -> None:
        self.reason = self.reason or signal.Signals(signum).name


class TelemetryRecorder:
    """Telemetry messages -> the MCAP file, watching the tick sequence (no sockets here). With
    `foxglove`, each tick (the state topic's when tick is not recorded) is also written in the
    Foxglove channels; a tick they cannot be made from is recorded as it came, warned about
    once on `out` and counted (foxglove_skipped)."""

    def __init__(self, rec: McapRecording, foxglove: FoxgloveChannels | None = None, out=None):
        self.rec = rec
        self.seq = TickSequence()
        self.undecodable = 0
        self.daemon_exited = False
        self._started = False
        self.foxglove = foxglove if rec.foxglove_channels else None
        self._foxglove_topic = next((t for t in (TOPIC_TICK, TOPIC_STATE) if t in rec.channels), None)
        self.foxglove_skipped = 0
        self._out = out

    def count_undecodable(self) -> None:
        self.undecodable += 1

    def _add_foxglove(self, body: dict, sequence: int) -> None:
        from scarabd.foxglove_frames import TOPIC_ROBOT_DESCRIPTION, BadTick, robot_description

        rec = self.rec
        if not rec.counts[TOPIC_ROBOT_DESCRIPTION]:  # once, at the first tick's time
            rec.add_foxglove(TOPIC_ROBOT_DESCRIPTION, robot_description(self.foxglove.urdf))
        try:
            messages = self.foxglove.frames.messages(body, stamp_ns=rec.log_time)
        except Exception as exc:  # garbage from the socket must not end the recording
            self.foxglove_skipped += 1
            if self.foxglove_skipped == 1:
                why = str(exc) if isinstance(exc, BadTick) else f"{type(exc).__name__}: {exc}"
                print(f"scarabd-recorder: warning: tick {body.get('tick')!r:.20} not written to the Foxglove "
                      f"channels ({why}); recorded as it came; further ones are counted in the summary",
                      file=self._out or sys.stderr, flush=True)
            return
        for topic, msg in messages.items():
            rec.add_foxglove(topic, msg, sequence)

    def handle(self, topic: str, body: dict) -> None:
        rec = self.rec
        if topic not in rec.channels:
            return
        tick = body.get("tick") if topic == TOPIC_TICK else None
        if isinstance(tick, int) and not isinstance(tick, bool):
            hole = self.seq.see(tick)
            if hole:
                rec.note("gap", after_tick=tick - hole - 1, missing=hole, missing_total=self.seq.missing,
                         gaps=len(self.seq.gaps))
            rec.add(topic, body, tick & 0xFFFFFFFF)
        else:
            rec.add(topic, body)
        if self.foxglove is not None and topic == self._foxglove_topic:
            self._add_foxglove(body, tick & 0xFFFFFFFF if isinstance(tick, int) and not isinstance(tick, bool) else 0)
        if not self._started:  # at the first message's time, not at 0
            rec.note("start", ticks=0)
            self._started = True
        if topic == TOPIC_EVENT and body.get("event") == "exit":
            self.daemon_exited = True
        rec.maybe_flush()

    def finish(self, meta: dict) -> str:
        """Close the file (summary, index, metadata); returns the one-line summary."""
        seq, rec = self.seq, self.rec
        rec.note("stop", ticks=seq.count, missing_total=seq.missing, gaps=len(seq.gaps))
        rec.finish({**meta, "ticks": seq.count, "first_tick": seq.first, "last_tick": seq.last,
                    "missing_ticks": seq.missing, "gaps": len(seq.gaps), "daemon_restarts": seq.restarts,
                    "undecodable": self.undecodable,
                    **({"foxglove_skipped": self.foxglove_skipped} if rec.foxglove_channels else {})})
        skipped = f"; {self.foxglove_skipped} ticks not in the Foxglove channels" if self.foxglove_skipped else ""
        return (f"{rec.path}: {seq.count} ticks" + (f" ({seq.first}..{seq.last})" if seq.first is not None else "")
                + f", {seq.missing} missing in {len(seq.gaps)} gaps; "
                + ", ".join(f"{n} {t}" for t, n in rec.counts.items() if t != TOPIC_TICK and not t.startswith("/"))
                + (f"; Foxglove channels {', '.join(rec.foxglove_channels)}" if rec.foxglove_channels else "")
                + skipped)


def subscribe(endpoint: str, topics, *, curve=None, rcvhwm: int = RCVHWM):
    """A SUB socket on the daemon's telemetry for these topics (the recorder's and the view's).
    curve: None, or (client KeyPair, server public key) for a CURVE-protected daemon."""
    import zmq

    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.linger = 0
    sub.rcvhwm = rcvhwm
    if curve is not None:
        from scarabd.security import make_curve_client

        make_curve_client(sub, *curve)
    sub.connect(endpoint)
    for topic in topics:
        sub.subscribe(topic.encode())
    return sub


def not_running(endpoint: str) -> str | None:
    """Why there is surely no daemon at an ipc:// endpoint (no socket file), else None."""
    from scarabd.endpoints import ipc_path

    sock_path = ipc_path(endpoint)
    if sock_path is not None and not sock_path.exists():
        return f"scarabd is not running (no socket at {sock_path})"
    return None


def no_telemetry(endpoint: str, wait: float, curve) -> str:
    hint = NO_REPLY_HINT if curve is None else CURVE_NO_REPLY_HINT
    return f"no telemetry from {endpoint} within {wait:g} s; scarabd {hint}"


DRAIN_LIMIT = 200  # messages per receive_all: 2 s of ticks, then the caller looks at its stop flag


def receive_all(sub, handle, undecodable, limit: int = DRAIN_LIMIT) -> None:
    """The messages queued on `sub` now, at most `limit`: handle(topic, body), or undecodable()
    for what is not a scarab-telemetry/1 message. Bounded, so that a reader slower than the
    telemetry (a busy host) still sees a signal between calls instead of draining forever."""
    import msgpack
    import zmq

    for _ in range(limit):  # drain what is queued before looking at the clock again
        try:
            frames = sub.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            return
        msg = decode_message(frames, msgpack)
        if msg is None:
            undecodable()
        else:
            handle(*msg)


def record(endpoint: str, path: Path, topics, *, duration: float | None = None, wait: float = 5.0,
           flush_interval: float = FLUSH_INTERVAL_S, overwrite: bool = False, stop: Stop | None = None,
           curve=None, out=None, foxglove: FoxgloveChannels | None = None) -> int:
    """Record until `duration`, a signal or the daemon's exit. Returns the exit status.
    curve: None, or (client KeyPair, server public key) for a CURVE-protected daemon.
    foxglove: also write the Foxglove channels of each tick (None: only the telemetry's)."""
    stop = stop or Stop()
    out = out or sys.stderr  # looked up now: a caller may have redirected it
    problem = not_running(endpoint)
    if problem is not None:
        print(f"scarabd-recorder: {problem}", file=out)
        return 1
    sub = subscribe(endpoint, topics, curve=curve)
    started_unix = time.time()
    reason = "duration"
    try:
        if not sub.poll(int(wait * 1000)):
            print(f"scarabd-recorder: {no_telemetry(endpoint, wait, curve)}", file=out)
            return 1
        # Only now, with telemetry flowing, is an old file replaced.
        recording = McapRecording(path, topics, flush_interval=flush_interval, overwrite=overwrite,
                                  foxglove=foxglove)
        recorder = TelemetryRecorder(recording, foxglove=foxglove, out=out)
        end = None if duration is None else time.monotonic() + duration
        print(f"scarabd-recorder: recording {', '.join(topics)}" + (" and the Foxglove channels" if foxglove else "")
              + f" from {endpoint} to {path}", file=out, flush=True)
        while not (stop.reason or recorder.daemon_exited or (end is not None and time.monotonic() >= end)):
            if not sub.poll(100):
                recorder.rec.maybe_flush()  # quiet topics still reach the disk on time
                continue
            receive_all(sub, recorder.handle, recorder.count_undecodable)
        reason = stop.reason or ("daemon_exit" if recorder.daemon_exited else "duration")
    finally:
        sub.close()
    line = recorder.finish({"schema": "scarab-recording/1", "telemetry": SCHEMA, "endpoint": endpoint,
                            "topics": ",".join(topics), "started_unix": f"{started_unix:.3f}", "stopped_by": reason})
    print(f"scarabd-recorder: {line}; stopped by {reason}", file=out, flush=True)
    return 0


def decode_message(frames, msgpack) -> tuple[str, dict] | None:
    """[topic, msgpack map] -> (topic, body); None for what is not a scarab-telemetry/1 message."""
    if len(frames) != 2:
        return None
    try:
        body = msgpack.unpackb(frames[1], raw=False)
        topic = frames[0].decode()
    except Exception:  # a peer that does not speak scarab-telemetry/1: skip, count
        return None
    return (topic, body) if isinstance(body, dict) else None


def parse_topics(text: str) -> tuple[str, ...]:
    topics = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    bad = [t for t in topics if t not in TOPICS]
    if not topics or bad:
        raise UserError(f"--topics: unknown topic {bad[0]!r}; topics are {', '.join(TOPICS)}" if bad
                        else "--topics: name at least one topic")
    return topics


def parse_args(argv):
    return build_parser().parse_args(argv)


def build_parser() -> argparse.ArgumentParser:
    from scarabd.cliutil import DefaultsHelpFormatter
    from scarabd.endpoints import client_endpoints

    p = argparse.ArgumentParser(prog="scarabd-recorder", description="Record scarabd telemetry to MCAP",
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("--mcap", required=True, metavar="FILE", help="output file (must not exist unless --force)")
    p.add_argument("--telemetry", default=None, metavar="ADDR",
                   help=f"daemon PUB address (default: $SCARABD_TELEMETRY, else found as scarabctl finds it: "
                        f"now {client_endpoints().telemetry})")
    p.add_argument("--topics", default=",".join(DEFAULT_TOPICS), metavar="LIST",
                   help=f"comma-separated, of {', '.join(TOPICS)} (default {','.join(DEFAULT_TOPICS)})")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default: until Ctrl-C)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="give up after S s without telemetry")
    p.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S, metavar="S",
                   help="close and fsync a chunk at least this often (what a crash can lose)")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    p.add_argument("--no-foxglove", dest="foxglove", action="store_false",
                   help="only the telemetry's channels, not also /tf, /scene, /pose, /joints and "
                        "/robot_description in Foxglove's schemas")
    p.add_argument("--robot", metavar="FILE", default=None,
                   help="robot description TOML of the Foxglove channels (default: the packaged SCARAB's)")
    p.add_argument("--server-key", metavar="FILE", default=None,
                   help="CURVE: the daemon's public key file (default: $SCARABD_SERVER_KEY, else no CURVE)")
    p.add_argument("--client-key", metavar="FILE", default=None,
                   help="CURVE: this client's secret key file (default: $SCARABD_CLIENT_KEY, else no CURVE)")
    return p



def main(argv=None) -> int:
    from scarabd.endpoints import client_endpoints
    from scarabd.security import client_curve

    args = parse_args(argv)
    stop = Stop()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        topics = parse_topics(args.topics)
        if args.duration is not None and not 0 < args.duration <= 7 * 86400:
            raise UserError("--duration must be in (0, 604800] s")
        if not 0 < args.wait <= 3600:
            raise UserError("--wait must be in (0, 3600] s")
        if not 0.05 <= args.flush_interval <= 60:
            raise UserError("--flush-interval must be in [0.05, 60] s")
        path = Path(args.mcap)
        check_output_path(path)
        if path.exists() and not args.force:
            raise UserError(f"{path}: exists (pass --force to overwrite)")
        curve = client_curve(args.server_key, args.client_key)
        foxglove = FoxgloveChannels.load(args.robot) if args.foxglove else None
    except (UserError, ValueError) as exc:  # ValueError: KeyFileError, RobotConfigError
        print(f"scarabd-recorder: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the --robot file
        print(f"scarabd-recorder: {args.robot}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    endpoint = client_endpoints(telemetry=args.telemetry).telemetry
    try:
        return record(endpoint, path, topics, duration=args.duration, wait=args.wait,
                      flush_interval=args.flush_interval, overwrite=args.force, stop=stop, curve=curve,
                      foxglove=foxglove)
    except OSError as exc:  # disk full, file removed under us: what is on disk stays readable
        print(f"scarabd-recorder: {path}: {exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
