"""`scarabctl calibrate`: swing each leg of the lifted robot in the air, calibrate its oe model on
that motion and load it (scarabd.calibration does the work, in the daemon).

    scarabctl calibrate [--legs LF,RM] [--swings N] [--on-stand] [--out DIR] [--no-load] [--wait]
    scarabctl calibrate --abort

Without --wait it prints that the calibration started and returns; `scarabctl status` shows its
progress. --wait follows the `calibration` events (and, should one be missed, the status) and
prints the result: exit 0 done, 1 refused, failed or aborted. Ctrl-C while waiting aborts the
calibration (as it stops a walk): the moving leg goes back to its hold position.
"""
from __future__ import annotations

import os
import sys
import time

from scarabd.client import Client, CommandFailed, DaemonUnavailable
from scarabd.commands import CALIBRATE_SWINGS, CALIBRATE_SWINGS_RANGE

TERMINAL = ("done", "aborted", "failed")
STATUS_EVERY_S = 2.0  # while waiting: a status poll when no event came for this long
SUBSCRIBE_SETTLE_S = 0.3  # a new SUB socket misses what is published before its subscription lands


def add_parser(sub) -> None:
    lo, hi = CALIBRATE_SWINGS_RANGE
    c = sub.add_parser("calibrate", help="swing each leg in the air, recording; calibrate the oe model on it "
                                         "and load it (the robot lifted, or --on-stand)")
    c.add_argument("--legs", default="all", metavar="LF,RM", help="the legs to calibrate, one after the other")
    c.add_argument("--swings", type=int, default=CALIBRATE_SWINGS, metavar="N",
                   help=f"the gait's swings per leg, {lo}-{hi} (a third held out for the decision levels)")
    c.add_argument("--on-stand", action="store_true",
                   help="the robot is on a stand or block, legs free: do not require it to be lifted")
    c.add_argument("--out", metavar="DIR", help="output folder, on the daemon's machine (default: "
                                                "calibration/DATE in the daemon's state folder)")
    c.add_argument("--no-load", action="store_true", help="write the log and models but do not load them")
    c.add_argument("--wait", action="store_true", help="follow the progress and print the result")
    c.add_argument("--abort", action="store_true", help="abort the calibration that is running")


def _fmt_mrad(values) -> str:
    return "/".join(f"{1e3 * v:.1f}" for v in values[1:])  # femur/tibia: the checked joints


def _subscribe(args):
    import zmq

    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.linger = 0
    if args.curve is not None:
        from scarabd.security import make_curve_client

        make_curve_client(sub, *args.curve)
    sub.connect(args.telemetry)
    sub.subscribe(b"event")
    return sub


def _line(ev: dict) -> str | None:
    phase = ev.get("phase")
    if phase == "planned":
        return f"planned: {ev.get('estimated_s')} s of swings"
    if phase == "leg":
        return f"{ev.get('leg')}: {ev.get('swings')} swings (leg {ev.get('index', 0) + 1} of {ev.get('of')})"
    if phase == "swing":
        if ev.get("swing") == ev.get("of") or ev.get("swing", 0) % 5 == 0:
            return f"{ev.get('leg')}: swing {ev.get('swing')}/{ev.get('of')}  ({100 * ev.get('progress', 0):.0f} % in all)"
        return None
    if phase == "fitting":
        secs = ", ".join(f"{k} {v:.0f} s" for k, v in (ev.get("leg_seconds") or {}).items())
        return f"swings done ({secs}); fitting off the control loop"
    if phase == "returning":
        return f"{ev.get('leg')}: back to its hold position ({ev.get('reason')})"
    return None


def _result(status: dict, aborting: bool = False) -> int:
    """Print the end of a run from its status snapshot; -> the exit status (an abort asked for
    here, ending aborted, is a success)."""
    phase = status.get("phase")
    if phase == "aborted" and aborting:
        print(f"calibrate: aborted ({status.get('reason')}) after {status.get('swings_done')} swings; nothing loaded")
        return 0
    if phase == "failed" or phase == "aborted":
        print(f"scarabctl: calibrate {phase}: {status.get('reason')}", file=sys.stderr)
        return 1
    r = status.get("result") or {}
    base = r.get("base_levels") or {}
    print(f"calibrate: done  -> {r.get('out')}")
    print(f"  log     {r.get('log')}")
    loaded = set(status.get("loaded") or [])
    for leg, lv in (r.get("levels") or {}).items():
        print(f"  {leg}      drift {_fmt_mrad(lv['drift'])}  h {_fmt_mrad(lv['cusum_h'])}  r_max {_fmt_mrad(lv['r_max'])} "
              f"mrad femur/tibia (shipped {_fmt_mrad(base.get('drift', [0, 0, 0]))}, {_fmt_mrad(base.get('cusum_h', [0, 0, 0]))},"
              f" {_fmt_mrad(base.get('r_max', [0, 0, 0]))})  {'loaded' if leg in loaded else 'not loaded'}  "
              f"{(r.get('models') or {}).get(leg)}")
    if r.get("spec"):
        print(f"  spec    {r['spec']}")
    if r.get("load_error"):
        print(f"scarabctl: {r['load_error']}", file=sys.stderr)
    return 0


def _follow(client: Client, sub, aborting: bool = False) -> int:
    last_status = 0.0
    try:
        while True:
            if sub is not None and sub.poll(500):
                import msgpack

                frames = sub.recv_multipart()
                ev = msgpack.unpackb(frames[-1], raw=False) if len(frames) == 2 else {}
                if ev.get("event") != "calibration":
                    continue
                if ev.get("phase") in TERMINAL:
                    return _result(client.call("status").get("calibration") or {}, aborting)
                line = _line(ev)
                if line:
                    print(line, flush=True)
                continue
            if time.monotonic() - last_status >= STATUS_EVERY_S:
                last_status = time.monotonic()
                cal = client.call("status").get("calibration") or {}
                if cal.get("phase") in TERMINAL:
                    return _result(cal, aborting)
    except KeyboardInterrupt:
        try:
            r = client.call("calibrate_abort")
            print(f"calibrate: aborting ({r.get('phase')}): the leg goes back to its hold position", file=sys.stderr)
        except (CommandFailed, DaemonUnavailable) as exc:
            print(f"scarabctl: calibrate --abort: {exc}", file=sys.stderr)
        return 130


def cmd_calibrate(client: Client, args) -> int:
    if args.abort:
        given = [o for o, v in (("--on-stand", args.on_stand), ("--out", args.out), ("--no-load", args.no_load),
                                ("--legs", args.legs != "all"), ("--swings", args.swings != CALIBRATE_SWINGS)) if v]
        if given:
            print(f"scarabctl: calibrate --abort takes no {given[0]}", file=sys.stderr)
            return 2
        r = client.call("calibrate_abort")
        print(f"calibrate --abort: ok  {r.get('phase')}")
        return _follow(client, None, aborting=True) if args.wait else 0
    lo, hi = CALIBRATE_SWINGS_RANGE
    if not lo <= args.swings <= hi:
        print(f"scarabctl: calibrate --swings must be {lo} to {hi}, got {args.swings}", file=sys.stderr)
        return 2
    request = {"legs": args.legs, "swings": args.swings, "on_stand": bool(args.on_stand), "load": not args.no_load}
    if args.out:
        request["out"] = os.path.abspath(os.path.expanduser(args.out))
    sub = None
    if args.wait:
        sub = _subscribe(args)
        time.sleep(SUBSCRIBE_SETTLE_S)
    try:
        r = client.call("calibrate", **request)
        print(f"calibrate: started  {','.join(r.get('legs') or [])}, {r.get('swings')} swings each, "
              f"{r.get('support')}  -> {r.get('out')}", flush=True)
        if not args.wait:
            return 0
        return _follow(client, sub)
    finally:
        if sub is not None:
            sub.close()
