"""scarabctl's subcommands: each sends its request(s), prints one result line (or JSON) and
returns the exit status. DaemonUnavailable and CommandFailed propagate to scarabd.ctl.main,
which prints them and exits 1.
"""
from __future__ import annotations

import json
import math
import os
import signal
import sys
import time

import msgpack
import zmq

from scarabd.client import CURVE_NO_REPLY_HINT, NO_REPLY_HINT, WALK_RESEND_S, Client, CommandFailed, DaemonUnavailable
from scarabd.ctl_format import SIMULATED_LEVELS, format_message, format_status
from scarabd.endpoints import ipc_problem
from scarabd.fault_injection import CLEAR
from scarabd.telemetry import TOPIC_STATE, json_safe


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
        injected = r.get("injected") or {}
        if injected:  # stderr: a warning, the command itself did what it says
            faults = ", ".join(f"{leg} {fault}" for leg, fault in injected.items())
            print(f"scarabctl: still injected ({faults}): those legs fall back again at their next update; "
                  f"`scarabctl inject clear` ends the faults, then rearm", file=sys.stderr)
        return 0
    target = {"legs": legs, "slot": slot}
    if args.budget_us is not None:  # else the daemon's default applies
        target["budget_us"] = args.budget_us
    if args.name == "load":
        r = client.call("estimator_load", file=os.path.abspath(args.file), kind=args.kind, **target)
    else:
        r = client.call("estimator", name=_absolute_spec(args.name), **target)
    print(f"estimator {args.name}: ok  {slot} {r.get('estimator')} on {','.join(r.get('legs') or [])}  "
          f"active {r.get('active')}  shadow {r.get('shadow')}")
    if slot == "active":
        _note_simulated_levels(client, r.get("legs") or [])
    return 0


def _note_simulated_levels(client: Client, legs) -> None:
    """On stderr, a note when the model just put on `legs` has decision levels simulated in
    our world (its file's provenance, as the status reports it): the robot's own are not."""
    try:
        report = (client.call("status").get("estimator") or {}).get("legs") or {}
    except (CommandFailed, DaemonUnavailable):
        return  # the load is done; the note is only a note
    simulated = [leg for leg in legs if (report.get(leg) or {}).get("levels") == SIMULATED_LEVELS]
    if simulated:
        print(f"scarabctl: note: its decision levels on {','.join(simulated)} were simulated in our world, not "
              "measured on this robot; `scarabctl calibrate` sets them on the robot", file=sys.stderr)


def cmd_inject(client: Client, args) -> int:
    result = client.call("inject", fault=args.fault, target=args.target, value=args.value)
    if args.fault == CLEAR:
        cleared = result.get("cleared") or []
        print("inject clear: ok  " + ("; ".join(cleared) if cleared else f"no fault injected on {args.target}"))
        return 0
    extra = {k: v for k, v in result.items() if k not in ("fault", "lifecycle", "robot")}
    print(f"inject {args.fault}: ok  {json.dumps(json_safe(extra))}")
    return 0


def cmd_status(client: Client, args) -> int:
    s = client.call("status")
    print(json.dumps(json_safe(s), indent=2) if args.json else format_status(s))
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


def cmd_telemetry(args) -> int:
    problem = ipc_problem(args.telemetry)
    if problem is not None:
        raise DaemonUnavailable(problem)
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
                hint = NO_REPLY_HINT if args.curve is None else CURVE_NO_REPLY_HINT
                raise DaemonUnavailable(f"no telemetry from {args.telemetry} within {args.wait:g} s; {hint}")
            frames = sub.recv_multipart()
            if len(frames) != 2:
                continue
            msg = msgpack.unpackb(frames[1], raw=False)
            topic = frames[0].decode(errors="replace")
            if args.json:
                print(json.dumps({"topic": topic, **json_safe(msg)}), flush=True)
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
    cmd = [sys.executable, "-m", "scarabd.recorder", "--telemetry", args.telemetry, "--mcap", args.mcap]
    if args.topics:
        cmd += ["--topics", ",".join(args.topics)]
    if args.duration is not None:
        cmd += ["--duration", repr(args.duration)]
    if args.force:
        cmd.append("--force")
    if not args.foxglove:
        cmd.append("--no-foxglove")
    if args.robot:
        cmd += ["--robot", args.robot]
    return _run_child(cmd, args)


def cmd_view(args) -> int:
    """Run the Foxglove view (scarabd.view) as its own process, like the recorder: it serves the
    telemetry over WebSocket until Ctrl-C or SIGTERM; never inside the daemon."""
    cmd = [sys.executable, "-m", "scarabd.view", "--telemetry", args.telemetry, "--host", args.host,
           "--port", str(args.port), "--wait", repr(args.wait)]
    if args.robot:
        cmd += ["--robot", args.robot]
    return _run_child(cmd, args)


def _run_child(cmd: list[str], args) -> int:
    """Start a client process of ours and wait for it; its exit status is ours. Ctrl-C reaches
    it too (one process group); SIGTERM (here a KeyboardInterrupt) is passed on as SIGINT."""
    import subprocess

    # key *files*, never keys, on the command line (ps shows it); the environment is inherited
    for flag, value in (("--server-key", args.server_key), ("--client-key", args.client_key)):
        if value:
            cmd += [flag, value]
    proc = subprocess.Popen(cmd)
    while True:
        try:
            return proc.wait()  # the child's status: 0 done, 1 no telemetry, 2 usage
        except KeyboardInterrupt:  # ours; the child finishes its work on SIGINT
            proc.send_signal(signal.SIGINT)


def cmd_keygen(args) -> int:
    from scarabd.security import check_key_name, generate_keypair, make_key_directory

    directory = os.path.expanduser(args.directory)  # also when the shell did not ('~/...' quoted)
    check_key_name(args.name)  # before a directory is made for nothing
    if make_key_directory(directory):
        print(f"created {directory} (mode 0700)")
    public, secret = generate_keypair(directory, args.name)
    print(f"wrote {public} (public: give it to the other side) and {secret} (secret, mode 0600: keep it)")
    return 0
