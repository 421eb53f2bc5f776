"""`scarabd`: the daemon's command line (argparse, configuration overrides, exit status).

Exit status: 0 a clean stop (signal or `shutdown`), 1 start-up failed or the run ended
unhealthy, 2 a bad configuration or command line. The process itself is scarabd.daemon.
"""
from __future__ import annotations

import argparse
import asyncio
import sys
from dataclasses import replace

from scarabd.config import ConfigError, DaemonConfig, load_config, parse_port
from scarabd.daemon import Daemon
from scarabd.logging_setup import configure_logging


def parse_args(argv):
    p = argparse.ArgumentParser(prog="scarabd", description="SCARAB controller daemon")
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: built-in defaults)")
    p.add_argument("--hal", choices=("mock", "emulator", "dynamixel"), help="servo backend (default: emulator)")
    p.add_argument("--port", action="append", default=[], metavar="BUS=PATH",
                   help="serial device of a bus for --hal dynamixel (default: the robot description's)")
    p.add_argument("--terrain", help="emulator world terrain: flat, steps, rough")
    p.add_argument("--command-endpoint", metavar="ADDR", help="ROUTER address (ipc:// or loopback tcp://)")
    p.add_argument("--telemetry-endpoint", metavar="ADDR", help="PUB address (ipc:// or loopback tcp://)")
    p.add_argument("--allow-remote", action="store_true", help="allow binding non-loopback addresses")
    p.add_argument("--deadman", type=float, metavar="S", help="walk command timeout, s (default 0.5)")
    p.add_argument("--fifo", choices=("auto", "on", "off"),
                   help="SCHED_FIFO for the control thread: auto = try and degrade, on = required")
    p.add_argument("--fault-injection", action="store_true",
                   help="accept `inject` commands (tests, soak runs, drills; never on by default)")
    p.add_argument("--log-format", choices=("auto", "json", "console"))
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.add_argument("--check-config", action="store_true",
                   help="validate the configuration, robot, estimator, keys and serial ports, then exit "
                        "0 (usable) or 2 (not), opening nothing")
    return p.parse_args(argv)


def config_from_args(args) -> DaemonConfig:
    cfg = load_config(args.config)
    overrides = {
        "hal": args.hal, "terrain": args.terrain, "command_endpoint": args.command_endpoint,
        "telemetry_endpoint": args.telemetry_endpoint, "log_format": args.log_format,
        "log_level": args.log_level,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if args.allow_remote:
        overrides["allow_remote"] = True
    if args.fault_injection:
        overrides["fault_injection"] = True
    if args.port:
        overrides["ports"] = tuple(sorted(parse_port(p) for p in args.port))
    if args.deadman is not None:
        if not 0.05 <= args.deadman <= 10.0:
            raise ConfigError(f"--deadman: expected 0.05-10 s, got {args.deadman}")
        overrides["deadman_timeout"] = args.deadman
    if args.fifo is not None:
        overrides["fifo"] = {"auto": None, "on": True, "off": False}[args.fifo]
    return replace(cfg, **overrides).check()


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"scarabd: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        from scarabd.check_config import check_config

        return check_config(cfg)
    configure_logging(cfg.log_level, cfg.log_format)
    return asyncio.run(Daemon(cfg).run())


if __name__ == "__main__":
    sys.exit(main())
