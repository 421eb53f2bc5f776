"""`scarabctl`: the command-line client of scarabd (commands, teleop, telemetry, record, view).

This module is the command line: arguments, CURVE keys, dispatch to the subcommands
(scarabd.ctl_commands, scarabd.teleop), and the exit status. Requests and their retries are
scarabd.client's (re-exported here: `from scarabd.ctl import Client, DaemonUnavailable`).

Exit status: 0 done (Ctrl-C or SIGTERM end a walk or telemetry so; a walk sends stop first),
1 the daemon is not answering or refused the command, 2 usage errors, 130 interrupted
elsewhere; `record` and `view` exit with their process's status.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys

from scarabd.cliutil import DefaultsHelpFormatter
from scarabd.ctl_calibrate import add_parser as add_calibrate_parser, cmd_calibrate
from scarabd.client import Client, CommandFailed, DaemonUnavailable
from scarabd.ctl_commands import (ESTIMATOR_ACTIONS, cmd_estimator, cmd_inject, cmd_keygen, cmd_named,
                                  cmd_record, cmd_simple, cmd_status, cmd_telemetry, cmd_view, cmd_walk)
from scarabd.endpoints import (COMMAND_SOCKET, ENV_COMMAND, ENV_TELEMETRY, TELEMETRY_SOCKET, client_endpoints,
                               search_dirs)
from scarabd.telemetry import TOPICS, TOPIC_STATE
from scarabd.view_options import add_options as add_view_options, option_problem as view_option_problem
from scarabd.teleop import cmd_teleop

__all__ = ["Client", "CommandFailed", "DaemonUnavailable", "main", "parse_args"]


CONNECTION_DEFAULTS = {"command_endpoint": None, "telemetry_endpoint": None, "timeout": 0.5, "retries": 3,
                       "server_key": None, "client_key": None}
NO_DAEMON_COMMANDS = ("keygen",)  # subcommands that never talk to the daemon
TELEMETRY_COMMANDS = ("telemetry", "record", "view")  # subcommands that only subscribe


def parse_args(argv, env=None):
    p = build_parser(env)
    args = p.parse_args(argv)
    args.endpoints = client_endpoints(args.command_endpoint, args.telemetry_endpoint, env)
    args.command_endpoint, args.telemetry = args.endpoints.command, args.endpoints.telemetry
    _check(p, args)
    return args


def _epilog(env) -> str:
    places = ", then ".join(str(d) for d in search_dirs(env))
    now = client_endpoints(env=env)
    return (
        "environment:\n"
        f"  {ENV_COMMAND:<20}the command endpoint when -c is not given\n"
        f"  {ENV_TELEMETRY:<20}the telemetry endpoint when -t is not given\n"
        f"  {'SCARABD_SERVER_KEY':<20}--server-key when not given\n"
        f"  {'SCARABD_CLIENT_KEY':<20}--client-key when not given\n"
        f"without -c/-t or those, the endpoints are {COMMAND_SOCKET} and {TELEMETRY_SOCKET} in the first of\n"
        f"{places} (the systemd service's) that holds {COMMAND_SOCKET}, else in the first;\n"
        f"now: {now.command}, {now.telemetry}\n"
        "The options above the subcommands also go after any of them (scarabctl record ... --server-key K).\n"
        "exit status: 0 done, 1 the daemon is not answering or refused, 2 usage error, 130 interrupted")


def _connection_options(p: argparse.ArgumentParser, env, defaults: bool) -> None:
    """The options that say how to reach the daemon. Before the subcommand they carry the
    defaults; after it (defaults=False) they are SUPPRESSed unless given, so they override the
    ones before only when present: one meaning in both places."""
    now = client_endpoints(env=env)
    where = " or ".join(str(d) for d in search_dirs(env))

    def d(name):
        return CONNECTION_DEFAULTS[name] if defaults else argparse.SUPPRESS

    p.add_argument("--command-endpoint", "-c", default=d("command_endpoint"), metavar="ADDR",
                   help=f"daemon ROUTER address (default: ${ENV_COMMAND}, else {COMMAND_SOCKET} in {where}, "
                        f"the first that has one: now {now.command})")
    p.add_argument("--telemetry-endpoint", "-t", default=d("telemetry_endpoint"), metavar="ADDR",
                   help=f"daemon PUB address (default: ${ENV_TELEMETRY}, else {TELEMETRY_SOCKET} next to the "
                        f"command socket: now {now.telemetry})")
    p.add_argument("--timeout", type=float, default=d("timeout"), metavar="S",
                   help=f"reply timeout per try (default: {CONNECTION_DEFAULTS['timeout']:g})")
    p.add_argument("--retries", type=int, default=d("retries"), metavar="N",
                   help=f"tries before giving up (default: {CONNECTION_DEFAULTS['retries']})")
    p.add_argument("--server-key", metavar="FILE", default=d("server_key"),
                   help="the daemon's public certificate (server.key): talk CURVE "
                        "(default: $SCARABD_SERVER_KEY, else no CURVE)")
    p.add_argument("--client-key", metavar="FILE", default=d("client_key"),
                   help="this client's secret certificate (NAME.key_secret, mode 0600) "
                        "(default: $SCARABD_CLIENT_KEY, else no CURVE)")


def build_parser(env=None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scarabctl", description="Command and watch scarabd",
                                epilog=_epilog(env), formatter_class=DefaultsHelpFormatter)
    _connection_options(p, env, defaults=True)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_subcommands(_Subcommands(sub, env))
    return p


class _Subcommands:
    """add_parser with the defaults formatter and, but for keygen, the connection options."""

    def __init__(self, sub, env):
        self.sub, self.env = sub, env

    def add_parser(self, name: str, help: str) -> argparse.ArgumentParser:
        sp = self.sub.add_parser(name, help=help, description=help, formatter_class=DefaultsHelpFormatter)
        if name not in NO_DAEMON_COMMANDS:
            _connection_options(sp.add_argument_group("connection (also before the subcommand)"),
                                self.env, defaults=False)
        return sp


def _add_subcommands(sub: _Subcommands) -> None:
    s = sub.add_parser("status", help="lifecycle, robot state, per-leg estimators, pose, loop statistics")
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
    t.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages (default: never)")
    t.add_argument("--json", action="store_true", help="one JSON object per line")
    t.add_argument("--wait", type=float, default=5.0, metavar="S", help="give up after S s without a message")
    rec = sub.add_parser("record", help="record telemetry to an MCAP file (a separate recorder process)")
    rec.add_argument("--mcap", required=True, metavar="FILE", help="output file (Foxglove, PlotJuggler, scarab log export)")
    rec.add_argument("--topics", nargs="+", choices=TOPICS, default=None, metavar="TOPIC",
                     help=f"of {', '.join(TOPICS)} (default: tick status event)")
    rec.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default: until Ctrl-C)")
    rec.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    rec.add_argument("--no-foxglove", dest="foxglove", action="store_false",
                     help="only the telemetry's channels, not also /tf, /scene, /pose, /joints and "
                          "/robot_description in Foxglove's schemas")
    rec.add_argument("--robot", metavar="FILE", default=None,
                     help="robot description TOML of the Foxglove channels (default: the packaged SCARAB's)")
    v = sub.add_parser("view", help="serve telemetry live to Foxglove over WebSocket (a separate view process; "
                                    "the view extra: pip install '.[view]')")
    add_view_options(v)
    for name, meta in (("gait", "tripod|wave|pentapod"), ("mode", "adaptive|regular")):
        g = sub.add_parser(name, help=f"select the {name} ({meta})")
        g.add_argument("name", metavar="NAME")
    e = sub.add_parser("estimator", help="select (KIND[:MODEL]) or load FILE, in shadow, promote, drop-shadow, rearm")
    e.add_argument("name", metavar="NAME", help="KIND[:MODEL], or load, promote, drop-shadow, rearm")
    e.add_argument("file", nargs="?", metavar="FILE", help="with load: the model file")
    e.add_argument("--kind", default="auto", help="with load: the model's kind (default: auto, read from the file)")
    e.add_argument("--leg", action="append", metavar="LEG", help="only this leg (repeatable; default all)")
    e.add_argument("--shadow", action="store_true", help="run it beside the active one, in telemetry only, until promote")
    e.add_argument("--budget-us", type=float, default=None, metavar="US",
                   help="CPU per leg update before the guard falls back to threshold "
                        "(default: the daemon's for loads, 300)")
    f = sub.add_parser("inject", help="inject a fault, or end them with `inject clear` "
                                      "(daemon started with --fault-injection only)")
    f.add_argument("fault", metavar="FAULT", help="e.g. stall_loop, estimator_raise, clear; `status --json` lists "
                                                  "what the daemon knows under \"faults\"")
    f.add_argument("--target", default="all", help="what the fault applies to (a leg, LF.femur, shadow, ...)")
    f.add_argument("--value", type=float, default=0.0, help="the fault's magnitude (seconds, degrees C, ...)")
    add_calibrate_parser(sub)
    k = sub.add_parser("keygen", help="write a CURVE key pair NAME.key (public) and NAME.key_secret (0600)")
    k.add_argument("directory", metavar="DIR", help="where to write the two files (made, mode 0700, if missing)")
    k.add_argument("--name", default="client", help="file name stem (the daemon's: server)")


def _check(p: argparse.ArgumentParser, args) -> None:
    """What argparse cannot check alone; a violation exits 2 with the usage line (p.error)."""
    if not args.timeout > 0:
        p.error("--timeout must be > 0 s")
    if args.retries < 1:
        p.error("--retries must be >= 1")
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
    if args.command == "view" and (problem := view_option_problem(args)) is not None:
        p.error(problem)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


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
    missing = args.endpoints.not_running("telemetry" if args.command in TELEMETRY_COMMANDS else "command")
    if missing is not None:  # no address given, and no daemon in any place looked in
        print(f"scarabctl: {missing}", file=sys.stderr)
        return 1
    # SIGTERM ends a walk like Ctrl-C does: through the `finally` that sends stop. SIGINT is set
    # too, not inherited: a shell starts a background job with SIGINT ignored, and `kill -INT`
    # must still end a walk, a recording or a view (which pass it on to their process).
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    client = Client(args.command_endpoint, args.timeout, args.retries, curve=args.curve)
    handlers = {"status": cmd_status, "walk": cmd_walk, "teleop": cmd_teleop,
                "gait": cmd_named, "mode": cmd_named, "estimator": cmd_estimator,
                "inject": cmd_inject, "calibrate": cmd_calibrate}
    try:
        if args.command == "telemetry":
            return cmd_telemetry(args)
        if args.command == "record":
            return cmd_record(args)
        if args.command == "view":
            return cmd_view(args)
        return handlers.get(args.command, cmd_simple)(client, args)
    except DaemonUnavailable as exc:
        print(f"scarabctl: {exc}", file=sys.stderr)
        return 1
    except CommandFailed as exc:
        print(f"scarabctl: {args.command} refused ({exc.code}): {exc.message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `scarabctl status | head`: the reader left, which is no error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second one at exit
        return 0
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
