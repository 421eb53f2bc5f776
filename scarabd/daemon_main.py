"""`scarabd`: the daemon's command line (argparse, configuration overrides, exit status).

Exit status: 0 a clean stop (signal or `shutdown`), 1 start-up failed or the run ended
unhealthy, 2 a bad configuration or command line. The process itself is scarabd.daemon.
"""
from __future__ import annotations

import argparse
import asyncio
import math
import sys
from dataclasses import replace

from scarabd.config import (BUDGET_US, HAL_KINDS, LOG_FORMATS, LOG_LEVELS, ConfigError, DaemonConfig, load_config,
                            parse_port)
from scarabd.daemon import Daemon
from scarabd.logging_setup import configure_logging


def _default(key: str, value) -> str:
    """'(default: [section] key of the config, else VALUE)': options override the file."""
    return f"(default: {key} from --config, else {value})"


def parse_args(argv):
    return build_parser().parse_args(argv)


def build_parser() -> argparse.ArgumentParser:
    d = DaemonConfig()
    p = argparse.ArgumentParser(
        prog="scarabd", description="SCARAB controller daemon",
        epilog="Options override the --config file's keys; every key and its default: docs/design/config.md. "
               "Exit status: 0 clean stop, 1 start-up failed or unhealthy, 2 bad configuration.")
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: none: the built-in defaults)")
    p.add_argument("--hal", choices=HAL_KINDS, help="servo backend " + _default("[hal] kind", d.hal))
    p.add_argument("--port", action="append", default=[], metavar="BUS=PATH",
                   help="serial device of a bus for --hal dynamixel, repeatable "
                        + _default("[hal] ports", "the robot description's"))
    p.add_argument("--terrain", help="emulator world terrain: flat, steps, rough " + _default("[hal] terrain", d.terrain))
    p.add_argument("--command-endpoint", metavar="ADDR", help="ROUTER address (ipc:// or loopback tcp://) "
                   + _default("[endpoints] command", d.command_endpoint))
    p.add_argument("--telemetry-endpoint", metavar="ADDR", help="PUB address (ipc:// or loopback tcp://) "
                   + _default("[endpoints] telemetry", d.telemetry_endpoint))
    p.add_argument("--allow-remote", action="store_true",
                   help="allow binding non-loopback addresses (they also need CURVE keys) "
                        + _default("[endpoints] allow_remote", "off"))
    p.add_argument("--deadman", type=float, metavar="S",
                   help="walk command timeout, s " + _default("[safety] deadman_timeout_s", d.deadman_timeout))
    p.add_argument("--estimator-budget-us", type=float, metavar="US",
                   help="CPU per leg estimator update; 3 of a leg's last 20 over it fall that leg back to "
                        f"threshold ({BUDGET_US[0]:g}-{BUDGET_US[1]:g}) "
                        + _default("[estimator] budget_us", f"{d.estimator_budget_us:g}"))
    p.add_argument("--fifo", choices=("auto", "on", "off"),
                   help="SCHED_FIFO for the control thread: auto = try and degrade, on = required "
                        + _default("[realtime] fifo", "auto"))
    p.add_argument("--fault-injection", action="store_true",
                   help="accept `inject` commands (tests, soak runs, drills) "
                        + _default("[testing] fault_injection", "off"))
    p.add_argument("--log-format", choices=LOG_FORMATS, help="log lines: json, console (coloured), auto = console on a terminal "
                        + _default("[log] format", d.log_format))
    p.add_argument("--log-level", choices=LOG_LEVELS, help="the least severe level logged " + _default("[log] level", d.log_level))
    p.add_argument("--check-config", action="store_true",
                   help="validate the configuration, robot, estimator, keys and serial ports, then exit "
                        "0 (usable) or 2 (not), opening nothing")
    return p


def _in_range(option: str, value: float, lo: float, hi: float, unit: str) -> float:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"{option}: expected {lo:g}-{hi:g} {unit}, got {value:g}")
    return value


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
        overrides["deadman_timeout"] = _in_range("--deadman", args.deadman, 0.05, 10.0, "s")
    if args.estimator_budget_us is not None:
        overrides["estimator_budget_us"] = _in_range("--estimator-budget-us", args.estimator_budget_us,
                                                     *BUDGET_US, "us per leg update")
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
