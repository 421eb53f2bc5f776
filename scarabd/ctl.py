"""`scarabctl`: the command-line client of scarabd (commands, teleop, telemetry).

Requests go over a DEALER socket with the lazy-pirate pattern: wait `--timeout` for the reply,
resend the *same* (client, seq) up to `--retries` times (the daemon answers a retry from its
cache, so nothing runs twice), then give up with one line and exit status 1.

Exit status: 0 done, 1 the daemon is not answering or refused the command, 2 usage errors.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import time
import uuid

import msgpack
import zmq

from scarabd import commands as proto
from scarabd.endpoints import default_command_endpoint, default_telemetry_endpoint, ipc_path
from scarabd.telemetry import TOPICS, TOPIC_STATE

WALK_RESEND_S = 0.1  # 5 refreshes per default 0.5 s deadman


class DaemonUnavailable(Exception):
    """No answer from the daemon: the message is the one line to print."""


class CommandFailed(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class Client:
    def __init__(self, endpoint: str, timeout: float = 0.5, retries: int = 3, ctx=None, curve=None):
        self.endpoint = endpoint
        self.curve = curve  # None, or (client KeyPair, server public key): scarabd.security
        self.timeout_ms = max(1, int(timeout * 1000))
        self.retries = max(1, retries)
        self.client_id = f"scarabctl-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.seq = int(time.time() * 1000) % 1_000_000 * 1000  # fresh per run, readable in logs
        self.ctx = ctx or zmq.Context.instance()
        self.sock = None

    def _socket(self):
        if self.sock is None:
            path = ipc_path(self.endpoint)
            if path is not None and not path.exists():
                raise DaemonUnavailable(f"scarabd is not running (no socket at {path})")
            self.sock = self.ctx.socket(zmq.DEALER)
            self.sock.linger = 0
            # A DEALER with no live peer blocks in send (after a refused CURVE handshake it has
            # none): bound the wait like a missing reply.
            self.sock.sndtimeo = self.timeout_ms
            if self.curve is not None:
                from scarabd.security import make_curve_client

                make_curve_client(self.sock, *self.curve)
            self.sock.connect(self.endpoint)
        return self.sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def call(self, cmd: str, **args) -> dict:
        """Send one request and return its result; CommandFailed on an error reply."""
        self.seq += 1
        payload = proto.request(self.client_id, self.seq, cmd, **args)
        sock = self._socket()
        for _ in range(self.retries):
            try:
                sock.send_multipart([b"", payload])
            except zmq.Again:  # waited timeout_ms for a peer to take it: this try is lost
                continue
            deadline = time.monotonic() + self.timeout_ms / 1000
            while (left := deadline - time.monotonic()) > 0:
                if not sock.poll(int(left * 1000) + 1):
                    break
                reply = self._decode(sock.recv_multipart())
                if reply is None or reply.get("seq") != self.seq:
                    continue  # a late answer to an earlier request
                if reply.get("ok"):
                    return reply.get("result") or {}
                err = reply.get("error") or {}
                raise CommandFailed(str(err.get("code")), str(err.get("message")))
        hint = "is it running?" if self.curve is None else "is it running, and is this client's key authorized?"
        raise DaemonUnavailable(
            f"no reply from scarabd at {self.endpoint} ({self.retries} tries, {self.timeout_ms} ms each); {hint}"
        )

    @staticmethod
    def _decode(frames):
        try:
            reply = msgpack.unpackb(frames[-1], raw=False)
        except Exception:
            return None
        return reply if isinstance(reply, dict) else None


# --- formatting -------------------------------------------------------------------------------------


def _f(v, fmt="+.3f") -> str:
    return "-" if v is None else format(v, fmt)


def format_status(s: dict) -> str:
    robot = s.get("robot") or {}
    cmd = s.get("command") or {}
    pose = s.get("pose")
    loop = s.get("loop") or {}
    last = loop.get("last_second") or {}
    rt = s.get("realtime") or {}
    v = cmd.get("velocity") or [0, 0, 0]
    lines = [
        f"scarabd {s.get('version')}  pid {s.get('pid')}  hal {s.get('hal')}  lifecycle {s.get('lifecycle')}"
        + (f"  ERROR: {s['error']}" if s.get("error") else ""),
        f"robot    {robot.get('state')}  gait {robot.get('gait')}  mode {robot.get('mode')}  "
        f"swing {robot.get('swing')}  estimator {robot.get('estimator')}  swings {robot.get('swings')}",
        f"command  vx {_f(v[0])} m/s  vy {_f(v[1])} m/s  yaw {_f(v[2])} rad/s  "
        f"deadman {_f(cmd.get('deadman_s'), '.2f')} s  deadman stops {cmd.get('deadman_stops')}",
    ]
    if pose:
        p = pose["position"]
        lines.append(f"pose     x {_f(p[0])} y {_f(p[1])} z {_f(p[2])} m  yaw {_f(math.degrees(pose['yaw']), '+.1f')} deg  ({pose['source']})")
    jit = last.get("jitter_us") or {}
    late = last.get("late_us") or {}
    lines.append(
        f"loop     ticks {loop.get('ticks')}  overruns {loop.get('overruns')}  "
        f"jitter p99 {_f(jit.get('p99'), '.0f')} us  late p99 {_f(late.get('p99'), '.0f')} us  "
        f"fifo {'yes' if rt.get('fifo') else 'no (' + str(rt.get('reason')) + ')'}"
    )
    return "\n".join(lines)


def format_tick(m: dict) -> str:
    r = m.get("robot") or {}
    v = (m.get("command") or {}).get("velocity") or [0, 0, 0]
    pose = m.get("pose")
    where = ""
    if pose:
        p = pose["position"]
        where = f"  x {_f(p[0])} y {_f(p[1])} yaw {_f(math.degrees(pose['yaw']), '+.1f')}deg"
    contacts = "".join("x" if c else "." for c in m.get("contact") or [])
    lp = m.get("loop") or {}
    return (f"t {m.get('t', 0):9.2f}  tick {m.get('tick')}  {m.get('lifecycle')}/{r.get('state')}  "
            f"v {_f(v[0])} {_f(v[1])} {_f(v[2])}{where}  contact {contacts}  late {_f(lp.get('late_us'), '.0f')}us")


def format_message(topic: str, m: dict) -> str:
    kind = m.get("type")
    if kind == "tick":
        return f"[{topic}] " + format_tick(m)
    if kind == "status":
        return f"[{topic}] " + format_status(m).replace("\n", " | ")
    if kind == "event":
        fields = " ".join(f"{k}={v}" for k, v in m.items() if k not in ("schema", "type", "t", "event"))
        return f"[{topic}] t {m.get('t', 0):9.2f}  {m.get('event')}  {fields}"
    return f"[{topic}] {m}"


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


# --- teleop (pure parts) -------------------------------------------------------------------------

ARROWS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}


def decode_keys(data: bytes) -> list[str]:
    """Raw terminal bytes -> key names (arrow escape sequences become up/down/left/right)."""
    keys, i = [], 0
    while i < len(data):
        b = data[i : i + 1]
        if b == b"\x1b" and data[i + 1 : i + 2] in (b"[", b"O") and data[i + 2 : i + 3] in ARROWS:
            keys.append(ARROWS[data[i + 2 : i + 3]])
            i += 3
            continue
        keys.append({b"\x03": "ctrl-c", b"\x04": "ctrl-d", b" ": "space", b"\x1b": "esc"}.get(b, b.decode("latin-1").lower()))
        i += 1
    return keys


TELEOP_KEYS = {
    "w": ("vx", +1), "up": ("vx", +1), "s": ("vx", -1), "down": ("vx", -1),
    "a": ("vy", +1), "left": ("vy", +1), "d": ("vy", -1), "right": ("vy", -1),
    "q": ("yaw_rate", +1), "e": ("yaw_rate", -1),
}
TELEOP_ACTIONS = {"space": "stop", "r": "stand", "f": "sit", "x": "quit", "ctrl-c": "quit", "ctrl-d": "quit", "esc": "quit"}
TELEOP_HELP = "w/s or up/down: forward/back  a/d or left/right: sideways  q/e: turn  space: stop  r: stand  f: sit  x: quit"


def teleop_key(key: str, velocity: dict, limits: dict, steps: int = 5) -> tuple[dict, str | None]:
    """One key press -> (new velocity, action). Each press moves an axis by 1/steps of its limit."""
    if key in TELEOP_ACTIONS:
        action = TELEOP_ACTIONS[key]
        if action == "stop":
            return {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, "stop"
        return velocity, action
    if key in TELEOP_KEYS:
        axis, sign = TELEOP_KEYS[key]
        lim = limits[axis]
        step = lim / steps
        v = dict(velocity)
        v[axis] = max(-lim, min(lim, round(v[axis] / step + sign) * step))  # on the grid: no drift
        return v, None
    return velocity, None


def teleop_line(velocity: dict, lifecycle: str, robot: str, note: str = "") -> str:
    v = velocity
    text = (f"vx {v['vx']:+.3f} m/s  vy {v['vy']:+.3f} m/s  yaw {v['yaw_rate']:+.3f} rad/s  "
            f"[{lifecycle}/{robot}]")
    return text + (f"  {note}" if note else "")


# --- subcommands ------------------------------------------------------------------------------------


def cmd_simple(client: Client, args) -> int:
    result = client.call(args.command)
    print(f"{args.command}: ok  lifecycle {result.get('lifecycle')}  robot {result.get('robot')}")
    return 0


def cmd_named(client: Client, args) -> int:
    result = client.call(args.command, name=args.name)
    pending = "  (from the next gait frame)" if result.get("pending") else ""
    print(f"{args.command} {args.name}: ok{pending}")
    return 0


ESTIMATOR_ACTIONS = ("load", "promote", "drop-shadow", "rearm")


def _absolute_spec(spec: str) -> str:
    """KIND:FILE[,FILE] with the files made absolute: the daemon does not share our directory."""
    kind, sep, rest = spec.partition(":")
    if not sep:
        return spec
    return kind + ":" + ",".join(os.path.abspath(p.strip()) if p.strip() else p for p in rest.split(","))


def cmd_estimator(client: Client, args) -> int:
    """estimator NAME | load FILE [--kind] [--leg ...] [--shadow] | promote | drop-shadow | rearm."""
    legs = ",".join(args.leg) if args.leg else "all"
    slot = "shadow" if args.shadow else "active"
    if args.name == "promote":
        r = client.call("estimator_promote")
        print(f"estimator promote: ok  {r.get('promoted')} on {','.join(r.get('legs') or [])}  active {r.get('active')}")
        return 0
    if args.name == "drop-shadow":
        r = client.call("estimator_drop_shadow")
        print(f"estimator drop-shadow: ok  dropped {r.get('dropped')}  active {r.get('active')}")
        return 0
    if args.name == "rearm":
        r = client.call("estimator_rearm", legs=legs)
        print(f"estimator rearm: ok  re-armed {','.join(r.get('rearmed') or []) or 'none (no leg in fallback)'}")
        return 0
    target = {"legs": legs, "slot": slot, "budget_us": args.budget_us}
    if args.name == "load":
        r = client.call("estimator_load", file=os.path.abspath(args.file), kind=args.kind, **target)
    else:
        r = client.call("estimator", name=_absolute_spec(args.name), **target)
    print(f"estimator {args.name}: ok  {slot} {r.get('estimator')} on {','.join(r.get('legs') or [])}  "
          f"active {r.get('active')}  shadow {r.get('shadow')}")
    return 0


def cmd_inject(client: Client, args) -> int:
    result = client.call("inject", fault=args.fault, target=args.target, value=args.value)
    extra = {k: v for k, v in result.items() if k not in ("fault", "lifecycle", "robot")}
    print(f"inject {args.fault}: ok  {json.dumps(_json_safe(extra))}")
    return 0


def cmd_status(client: Client, args) -> int:
    s = client.call("status")
    print(json.dumps(_json_safe(s), indent=2) if args.json else format_status(s))
    return 0


def cmd_walk(client: Client, args) -> int:
    v = {"vx": args.vx, "vy": args.vy, "yaw_rate": args.yaw}
    result = client.call("walk", **v)
    applied = result.get("velocity", [0, 0, 0])
    note = "  (scaled to the gait's stride limit)" if result.get("clamped") else ""
    print(f"walking: vx {applied[0]:+.4f} m/s  vy {applied[1]:+.4f} m/s  yaw {applied[2]:+.4f} rad/s{note}")
    end = math.inf if args.duration is None else time.monotonic() + args.duration
    try:
        nxt = time.monotonic() + WALK_RESEND_S
        while nxt < end:
            time.sleep(max(0.0, nxt - time.monotonic()))
            client.call("walk", **v)  # keeps the deadman fed
            nxt += WALK_RESEND_S
        time.sleep(max(0.0, min(end, nxt) - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        try:
            client.call("stop")
        except (CommandFailed, DaemonUnavailable):
            pass  # the deadman stops the robot anyway
    print("stopped")
    return 0


def cmd_teleop(client: Client, args) -> int:
    import termios
    import tty

    if not sys.stdin.isatty():
        print("scarabctl: teleop needs a terminal on stdin", file=sys.stderr)
        return 2
    status = client.call("status")
    limits = status["limits"]
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    out = sys.stdout
    velocity = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}
    state = (status.get("lifecycle"), (status.get("robot") or {}).get("state"))
    walking = False
    note = ""
    try:
        tty.setcbreak(fd)  # keys arrive one by one, no echo; Ctrl-C arrives as a byte below
        attrs = termios.tcgetattr(fd)
        attrs[3] &= ~termios.ISIG
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        out.write(TELEOP_HELP + "\n")  # after the mode switch, which flushes pending input
        last_send = 0.0
        while True:
            ready, _, _ = select.select([fd], [], [], WALK_RESEND_S)
            action = None
            if ready:
                for key in decode_keys(os.read(fd, 64)):
                    velocity, act = teleop_key(key, velocity, limits)
                    action = act or action
            if action == "quit":
                break
            try:
                if action in ("stand", "sit"):
                    r = client.call(action)
                    state, note = (r.get("lifecycle"), r.get("robot")), ""
                moving = any(velocity.values())
                if action == "stop" or (walking and not moving):
                    r = client.call("stop")
                    state, walking = (r.get("lifecycle"), r.get("robot")), False
                elif moving and (ready or time.monotonic() - last_send >= WALK_RESEND_S):
                    r = client.call("walk", **velocity)
                    state, walking, note = (r.get("lifecycle"), r.get("robot")), True, ""
                    last_send = time.monotonic()
            except CommandFailed as exc:
                note = f"refused: {exc.message}"
                velocity, walking = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, False
            out.write("\r\x1b[K" + teleop_line(velocity, *state, note))
            out.flush()
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        out.write("\n")
        try:
            if walking:
                client.call("stop")
        except (CommandFailed, DaemonUnavailable):
            pass
    return 0


def cmd_telemetry(args) -> int:
    path = ipc_path(args.telemetry)
    if path is not None and not path.exists():
        raise DaemonUnavailable(f"scarabd is not running (no socket at {path})")
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.linger = 0
    sub.rcvhwm = 1000
    if args.curve is not None:
        from scarabd.security import make_curve_client

        make_curve_client(sub, *args.curve)
    sub.connect(args.telemetry)
    for topic in args.topic or [TOPIC_STATE]:
        sub.subscribe(topic.encode())
    n = 0
    try:
        while args.count is None or n < args.count:
            if not sub.poll(int(args.wait * 1000)):
                raise DaemonUnavailable(f"no telemetry from {args.telemetry} within {args.wait:g} s; is scarabd running?")
            frames = sub.recv_multipart()
            if len(frames) != 2:
                continue
            msg = msgpack.unpackb(frames[1], raw=False)
            topic = frames[0].decode(errors="replace")
            if args.json:
                print(json.dumps({"topic": topic, **_json_safe(msg)}), flush=True)
            else:
                print(format_message(topic, msg), flush=True)
            n += 1
    except KeyboardInterrupt:
        pass
    finally:
        sub.close()
    return 0


def cmd_record(args) -> int:
    """Run the recorder (scarabd.recorder) as its own process and wait for it in the foreground:
    recording never shares this process's GIL or sockets, so teleop and recording do not
    disturb each other. Ctrl-C reaches both (one process group); SIGTERM is passed on."""
    import subprocess

    cmd = [sys.executable, "-m", "scarabd.recorder", "--telemetry", args.telemetry, "--mcap", args.mcap]
    if args.topics:
        cmd += ["--topics", ",".join(args.topics)]
    if args.duration is not None:
        cmd += ["--duration", repr(args.duration)]
    if args.force:
        cmd.append("--force")
    # key *files*, never keys, on the command line (ps shows it); the environment is inherited
    for flag, value in (("--server-key", args.server_key), ("--client-key", args.client_key)):
        if value:
            cmd += [flag, value]
    proc = subprocess.Popen(cmd)
    while True:
        try:
            return proc.wait()  # the recorder's status: 0 recorded, 1 no telemetry, 2 usage
        except KeyboardInterrupt:  # ours; the recorder finishes its file on SIGINT
            proc.send_signal(signal.SIGINT)


def parse_args(argv):
    p = argparse.ArgumentParser(prog="scarabctl", description="Command and watch scarabd")
    p.add_argument("--command-endpoint", "-c", default=None, metavar="ADDR",
                   help=f"daemon ROUTER address (default {default_command_endpoint()})")
    p.add_argument("--telemetry-endpoint", "-t", default=None, metavar="ADDR",
                   help=f"daemon PUB address (default {default_telemetry_endpoint()})")
    p.add_argument("--timeout", type=float, default=0.5, metavar="S", help="reply timeout per try (default 0.5)")
    p.add_argument("--retries", type=int, default=3, metavar="N", help="tries before giving up (default 3)")
    p.add_argument("--server-key", metavar="FILE", default=None,
                   help="the daemon's public certificate (server.key): talk CURVE (env SCARABD_SERVER_KEY)")
    p.add_argument("--client-key", metavar="FILE", default=None,
                   help="this client's secret certificate (NAME.key_secret, mode 0600) (env SCARABD_CLIENT_KEY)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("status", help="lifecycle, robot state, pose, loop statistics")
    s.add_argument("--json", action="store_true", help="print the status as JSON")
    for name, text in (("stand", "stand up (turns torque on)"), ("sit", "sit down and turn torque off"),
                       ("stop", "stop walking (feet down, stand)"), ("reset", "leave the error state"),
                       ("shutdown", "sit down, torque off, stop the daemon")):
        sub.add_parser(name, help=text)
    w = sub.add_parser("walk", help="walk, refreshing the deadman, then stop")
    w.add_argument("--vx", type=float, default=0.0, help="forward m/s")
    w.add_argument("--vy", type=float, default=0.0, help="leftward m/s")
    w.add_argument("--yaw", type=float, default=0.0, help="yaw rate rad/s (+ = counter-clockwise)")
    w.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default: until Ctrl-C)")
    sub.add_parser("teleop", help="drive with the keyboard")
    t = sub.add_parser("telemetry", help="print telemetry messages")
    t.add_argument("--topic", action="append", choices=TOPICS, help=f"topic (repeatable; default {TOPIC_STATE})")
    t.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    t.add_argument("--json", action="store_true", help="one JSON object per line")
    t.add_argument("--wait", type=float, default=5.0, metavar="S", help="give up after S s without a message")
    rec = sub.add_parser("record", help="record telemetry to an MCAP file (a separate recorder process)")
    rec.add_argument("--mcap", required=True, metavar="FILE", help="output file (Foxglove, PlotJuggler, scarab log export)")
    rec.add_argument("--topics", nargs="+", choices=TOPICS, default=None, metavar="TOPIC",
                     help=f"of {', '.join(TOPICS)} (default tick status event)")
    rec.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default: until Ctrl-C)")
    rec.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    for name, meta in (("gait", "tripod|wave|pentapod"), ("mode", "adaptive|regular")):
        g = sub.add_parser(name, help=f"select the {name} ({meta})")
        g.add_argument("name", metavar="NAME")
    e = sub.add_parser("estimator", help="select (KIND[:MODEL]) or load FILE, in shadow, promote, drop-shadow, rearm")
    e.add_argument("name", metavar="NAME", help="KIND[:MODEL], or load, promote, drop-shadow, rearm")
    e.add_argument("file", nargs="?", metavar="FILE", help="with load: the model file")
    e.add_argument("--kind", default="auto", help="with load: the model's kind (default: read from the file)")
    e.add_argument("--leg", action="append", metavar="LEG", help="only this leg (repeatable; default all)")
    e.add_argument("--shadow", action="store_true", help="run it beside the active one, in telemetry only, until promote")
    e.add_argument("--budget-us", type=float, default=300.0, metavar="US",
                   help="CPU per leg update before the guard falls back to threshold (default 300)")
    f = sub.add_parser("inject", help="inject a fault (daemon started with --fault-injection only)")
    f.add_argument("fault", metavar="FAULT", help="e.g. stall_loop; `status` lists what the daemon knows")
    f.add_argument("--target", default="all", help="what the fault applies to (a leg, LF.femur, ...)")
    f.add_argument("--value", type=float, default=0.0, help="the fault's magnitude (seconds, degrees C, ...)")
    k = sub.add_parser("keygen", help="write a CURVE key pair NAME.key (public) and NAME.key_secret (0600)")
    k.add_argument("directory", metavar="DIR", help="where to write the two files (must exist)")
    k.add_argument("--name", default="client", help="file name stem (default client; the daemon's: server)")
    args = p.parse_args(argv)
    args.command_endpoint = args.command_endpoint or os.environ.get("SCARABD_COMMAND") or default_command_endpoint()
    args.telemetry = args.telemetry_endpoint or os.environ.get("SCARABD_TELEMETRY") or default_telemetry_endpoint()
    if args.command == "walk" and args.duration is not None and not 0 < args.duration <= 3600:
        p.error("--duration must be in (0, 3600] s")
    if args.command == "telemetry" and args.count is not None and args.count < 1:
        p.error("--count must be >= 1")
    if args.command == "estimator":
        if (args.name == "load") != (args.file is not None):
            p.error("estimator: a FILE goes with load and only with load (estimator load FILE)")
        if args.name in ESTIMATOR_ACTIONS[1:] and (args.shadow or args.kind != "auto" or (args.leg and args.name != "rearm")):
            p.error(f"estimator {args.name}: takes no --shadow, --kind" + ("" if args.name == "rearm" else " or --leg"))
        if args.name not in ("load",) and args.kind != "auto":
            p.error("estimator: --kind goes with load")
    if args.command == "record" and args.duration is not None and not 0 < args.duration <= 7 * 86400:
        p.error("--duration must be in (0, 604800] s")
    return args


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def cmd_keygen(args) -> int:
    from scarabd.security import generate_keypair

    public, secret = generate_keypair(args.directory, args.name)
    print(f"wrote {public} (public: give it to the other side) and {secret} (secret, mode 0600: keep it)")
    return 0


def curve_from_args(args):
    """(client KeyPair, server public key) when CURVE was asked for, else None; KeyFileError."""
    from scarabd.security import client_curve

    return client_curve(args.server_key, args.client_key)


def main(argv=None) -> int:
    args = parse_args(argv)
    from scarabd.security import KeyFileError

    if args.command == "keygen":
        try:
            return cmd_keygen(args)
        except KeyFileError as exc:
            print(f"scarabctl: {exc}", file=sys.stderr)
            return 2
    try:
        args.curve = curve_from_args(args)
    except KeyFileError as exc:
        print(f"scarabctl: {exc}", file=sys.stderr)
        return 2
    # SIGTERM ends a walk like Ctrl-C does: through the `finally` that sends stop.
    signal.signal(signal.SIGTERM, _interrupt)
    client = Client(args.command_endpoint, args.timeout, args.retries, curve=args.curve)
    handlers = {"status": cmd_status, "walk": cmd_walk, "teleop": cmd_teleop,
                "gait": cmd_named, "mode": cmd_named, "estimator": cmd_estimator,
                "inject": cmd_inject}
    try:
        if args.command == "telemetry":
            return cmd_telemetry(args)
        if args.command == "record":
            return cmd_record(args)
        return handlers.get(args.command, cmd_simple)(client, args)
    except DaemonUnavailable as exc:
        print(f"scarabctl: {exc}", file=sys.stderr)
        return 1
    except CommandFailed as exc:
        print(f"scarabctl: {args.command} refused ({exc.code}): {exc.message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
