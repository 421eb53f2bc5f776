"""The daemon's TOML configuration: defaults, validation with clear errors, estimator names.

Every key has a default, so `scarabd` with no file runs the emulator world on the default ipc
endpoints. Unknown sections and keys are errors (a typo must not silently become a default).
Sections: [robot] [hal] [endpoints] [safety] [gait] [estimator] [realtime] [telemetry] [log]
[systemd] [security]; `DaemonConfig` holds them all, flattened, with their defaults.

Every key, its default and who reads it: docs/design/config.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from gait.controller import GaitMode
from gait.patterns import GAIT_NAMES
from gait.toml_file import load_toml
from gait.trajectory import SwingShape
from scarabd.endpoints import (EndpointError, check_endpoint, default_command_endpoint, default_telemetry_endpoint,
                               is_local)

HAL_KINDS = ("emulator", "mock", "dynamixel")
LOG_LEVELS = ("debug", "info", "warning", "error")
LOG_FORMATS = ("auto", "json", "console")
# Estimator guard, us of CPU per leg update: the budget's range is `estimator load --budget-us`'s
# (scarabd.commands); a hard limit over half the 10 ms tick would let one update cost deadlines.
BUDGET_US = (10.0, 2000.0)
HARD_LIMIT_US = (10.0, 5000.0)


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file, key and problem."""


# --- estimators by name (DESIGN 5.2: KIND or KIND:MODEL_FILE), from estimator.registry ---------


def estimator_names() -> list[str]:
    from estimator.registry import ALIASES, KINDS

    return sorted([*KINDS, *ALIASES])


def estimator_kind(spec: str) -> str:
    """Check `KIND[:MODEL_FILE]` without loading anything; ValueError with one clear line."""
    from estimator.registry import parse_spec

    return parse_spec(spec).kind


def build_estimator(spec: str, robot):
    """Build the estimator (may read model files: keep it off the control thread). Its online
    adaptation runs in a worker process, so the control thread only decides."""
    from estimator.registry import make_estimator

    return make_estimator(spec, robot, offload_adaptation=True)


# --- the configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class DaemonConfig:
    robot_description: str | None = None
    hal: str = "emulator"
    ports: tuple = ()  # ((bus, device path), ...) for the dynamixel HAL; () = the robot description's
    packet_timeout_ms: float | None = None  # dynamixel HAL; None = 2 x latency timer + 1 ms
    terrain: str = "flat"
    seed: int = 0
    emulator_process: bool = True  # the emulator world in its own process (hal.emulator.world_process)
    command_endpoint: str = field(default_factory=default_command_endpoint)
    telemetry_endpoint: str = field(default_factory=default_telemetry_endpoint)
    allow_remote: bool = False
    deadman_timeout: float = 0.5
    max_consecutive_overruns: int = 25
    shutdown_timeout: float = 20.0
    # scarabd.safety.SafetyConfig, field by field (safety_<name>); see safety_config()
    safety_on_servo_lost: str = "stop"
    safety_temperature_reduce_c: float = 60.0
    safety_temperature_stop_c: float = 66.0
    safety_reduced_torque: float = 0.6
    safety_load_limit: float = 0.9
    safety_load_s: float = 2.0
    safety_lifted_s: float = 0.2
    safety_landed_s: float = 0.3
    safety_stale_s: float = 0.5
    safety_supported: float = 0.5
    safety_flipped_support: float = -0.5
    safety_tilt_limit_rad: float = 0.6
    safety_belly_clearance_m: float = 0.005
    safety_flipped_s: float = 0.3
    safety_tilted_s: float = 0.5
    safety_flipped_torque: float = 0.5
    gait: str = "tripod"
    mode: str = "adaptive"
    swing: str = "triangle"
    estimator: str = "recommended"
    # estimator.guarded.GuardPolicy: CPU per leg update before the leg falls back to threshold
    estimator_budget_us: float = 300.0  # k=3 of a leg's last n=20 updates over it
    estimator_hard_limit_us: float = 2000.0  # 3 of a leg's last 200 updates over it fall back
    fifo: bool | None = None  # None = try, degrade with a warning if refused
    rt_priority: int = 45  # below the kernel's threaded IRQs at 50 (reference 2.1)
    rt_cpu: int | None = None
    mlock: bool = False
    timer_slack_ns: int = 1000
    switch_interval: float = 0.0005  # s; bounds how long the asyncio thread can hold the GIL
    spin_us: int = 200  # the control thread wakes this early and spins to the deadline (clock.DeadlineSleeper)
    telemetry_decimation: int = 10
    telemetry_hwm: int = 1000  # per subscriber, ~10 s of ticks: a recorder that stalls briefly loses none
    log_level: str = "info"
    log_format: str = "auto"
    fault_injection: bool = False  # accept `inject` commands (tests, soak, drills)
    watchdog_heartbeat_timeout: float = 0.25  # s without a finished tick = unhealthy
    watchdog_stale_bus: float = 1.0  # s without any servo read = unhealthy
    watchdog_overrun_storm: float = 0.5  # fraction of deadlines skipped between checks
    curve_secret_key: str | None = None  # the server's secret certificate (scarabctl keygen)
    curve_authorized_clients: str | None = None  # directory of allowed clients' *.key files

    @property
    def curve(self) -> bool:
        return self.curve_secret_key is not None

    def safety_config(self):
        from scarabd.safety import SafetyConfig

        return SafetyConfig(
            on_servo_lost=self.safety_on_servo_lost, temperature_reduce_c=self.safety_temperature_reduce_c,
            temperature_stop_c=self.safety_temperature_stop_c, reduced_torque=self.safety_reduced_torque,
            load_limit=self.safety_load_limit, load_s=self.safety_load_s, lifted_s=self.safety_lifted_s,
            landed_s=self.safety_landed_s, stale_s=self.safety_stale_s, supported=self.safety_supported,
            flipped_support=self.safety_flipped_support, tilt_limit_rad=self.safety_tilt_limit_rad,
            belly_clearance_m=self.safety_belly_clearance_m, flipped_s=self.safety_flipped_s,
            tilted_s=self.safety_tilted_s, flipped_torque=self.safety_flipped_torque)

    def guard_policy(self):
        """The estimator guard's policy for the daemon's estimators (ValueError if impossible)."""
        from estimator.guarded import GuardPolicy

        return GuardPolicy(budget_ns=round(self.estimator_budget_us * 1000),
                           hard_ns=round(self.estimator_hard_limit_us * 1000))

    def check(self) -> "DaemonConfig":
        """Cross-field checks that apply after command-line overrides too."""
        try:
            self.safety_config().check()
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if self.estimator_budget_us > self.estimator_hard_limit_us:
            raise ConfigError(f"estimator: the budget ({self.estimator_budget_us:g} us: [estimator] budget_us or "
                              f"--estimator-budget-us) exceeds hard_limit_us ({self.estimator_hard_limit_us:g} us); "
                              "updates over the hard limit fall back sooner, so the budget must not be above it")
        try:
            check_endpoint(self.command_endpoint, allow_remote=self.allow_remote, what="command endpoint")
            check_endpoint(self.telemetry_endpoint, allow_remote=self.allow_remote, what="telemetry endpoint")
        except EndpointError as exc:
            raise ConfigError(str(exc)) from None
        if self.command_endpoint == self.telemetry_endpoint:
            raise ConfigError(f"command and telemetry endpoints are both {self.command_endpoint!r}")
        if self.hal not in HAL_KINDS:
            raise ConfigError(f"hal {self.hal!r}: expected one of {', '.join(HAL_KINDS)}")
        if (self.curve_secret_key is None) != (self.curve_authorized_clients is None):
            raise ConfigError("security: server_secret_key and authorized_clients go together "
                              "(CURVE needs the server's key and the list of clients it accepts)")
        if not self.curve:
            for address in (self.command_endpoint, self.telemetry_endpoint):
                if not is_local(address):
                    # Remote teleop goes through CURVE (issue 8): a robot that walks on command is
                    # never reachable in clear text, --allow-remote or not.
                    raise ConfigError(
                        f"endpoint {address!r} is reachable from the network but CURVE is off; set "
                        "[security] server_secret_key and authorized_clients (scarabctl keygen), or "
                        "bind loopback and use an SSH tunnel")
        return self


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _choice(options):
    def check(v):
        if v not in options:
            return f"expected one of {', '.join(map(str, options))}"
    return check


def _number(lo, hi):
    def check(v):
        if not _is_number(v) or not lo <= v <= hi:
            return f"expected a number in [{lo}, {hi}]"
    return check


def _integer(lo, hi):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            return f"expected an integer in [{lo}, {hi}]"
    return check


def _string(v):
    if not isinstance(v, str) or not v:
        return "expected a non-empty string"


def _boolean(v):
    if not isinstance(v, bool):
        return "expected true or false"


def _fifo(v):
    if v != "auto" and not isinstance(v, bool):
        return 'expected "auto", true or false'


def _estimator(v):
    if not isinstance(v, str):
        return "expected a string KIND or KIND:MODEL_FILE"
    try:
        estimator_kind(v)
    except ValueError as exc:
        return str(exc)


def _ports(v):
    if not isinstance(v, dict) or not v:
        return "expected a table of bus = device path"
    for bus, path in v.items():
        if not isinstance(path, str) or not path.startswith("/"):
            return f"bus {bus!r}: expected an absolute device path, got {path!r}"
    return None


def parse_port(text: str) -> tuple[str, str]:
    """--port BUS=PATH -> (bus, path)."""
    bus, sep, path = text.partition("=")
    if not sep or not bus or not path.startswith("/"):
        raise ConfigError(f"--port {text!r}: expected BUS=/dev/PATH, e.g. left=/dev/ttyUSB0")
    return bus, path


# section -> key -> (DaemonConfig field, check, converter)
_KEYS: dict[str, dict[str, tuple[str, Callable, Callable]]] = {
    "robot": {"description": ("robot_description", _string, str)},
    "hal": {
        "kind": ("hal", _choice(HAL_KINDS), str),
        "terrain": ("terrain", _string, str),
        "seed": ("seed", _integer(0, 2**31 - 1), int),
        "ports": ("ports", _ports, lambda v: tuple(sorted(v.items()))),
        "packet_timeout_ms": ("packet_timeout_ms", _number(0.5, 50.0), float),
        "emulator_process": ("emulator_process", _boolean, bool),
    },
    "endpoints": {
        "command": ("command_endpoint", _string, str),
        "telemetry": ("telemetry_endpoint", _string, str),
        "allow_remote": ("allow_remote", _boolean, bool),
    },
    "safety": {
        "deadman_timeout_s": ("deadman_timeout", _number(0.05, 10.0), float),
        "max_consecutive_overruns": ("max_consecutive_overruns", _integer(1, 10_000), int),
        "shutdown_timeout_s": ("shutdown_timeout", _number(1.0, 300.0), float),
        "on_servo_lost": ("safety_on_servo_lost", _choice(("stop", "five_legs")), str),
        "temperature_reduce_c": ("safety_temperature_reduce_c", _number(30.0, 69.0), float),
        "temperature_stop_c": ("safety_temperature_stop_c", _number(30.0, 69.0), float),
        "reduced_torque": ("safety_reduced_torque", _number(0.1, 0.95), float),
        "load_limit": ("safety_load_limit", _number(0.1, 1.0), float),
        "load_s": ("safety_load_s", _number(0.1, 60.0), float),
        "lifted_s": ("safety_lifted_s", _number(0.05, 5.0), float),
        "stale_s": ("safety_stale_s", _number(0.05, 10.0), float),
        "landed_s": ("safety_landed_s", _number(0.05, 5.0), float),
        "supported": ("safety_supported", _number(0.1, 1.5), float),
        "flipped_support": ("safety_flipped_support", _number(-2.0, -0.1), float),
        "tilt_limit_rad": ("safety_tilt_limit_rad", _number(0.1, 1.5), float),
        "belly_clearance_m": ("safety_belly_clearance_m", _number(0.0, 0.05), float),
        "flipped_s": ("safety_flipped_s", _number(0.05, 5.0), float),
        "tilted_s": ("safety_tilted_s", _number(0.05, 10.0), float),
        "flipped_torque": ("safety_flipped_torque", _number(0.1, 1.0), float),
    },
    "gait": {
        "gait": ("gait", _choice(GAIT_NAMES), str),
        "mode": ("mode", _choice([m.value for m in GaitMode]), str),
        "swing": ("swing", _choice([s.value for s in SwingShape]), str),
    },
    "estimator": {
        "name": ("estimator", _estimator, str),
        "budget_us": ("estimator_budget_us", _number(*BUDGET_US), float),
        "hard_limit_us": ("estimator_hard_limit_us", _number(*HARD_LIMIT_US), float),
    },
    "realtime": {
        "fifo": ("fifo", _fifo, lambda v: None if v == "auto" else v),
        "priority": ("rt_priority", _integer(1, 98), int),
        "cpu": ("rt_cpu", _integer(-1, 1023), lambda v: None if v < 0 else v),
        "mlock": ("mlock", _boolean, bool),
        "timer_slack_ns": ("timer_slack_ns", _integer(1, 10_000_000), int),
        "switch_interval_s": ("switch_interval", _number(0.0001, 0.1), float),
        "spin_us": ("spin_us", _integer(0, 2000), int),
    },
    "telemetry": {
        "decimation": ("telemetry_decimation", _integer(1, 1000), int),
        "hwm": ("telemetry_hwm", _integer(1, 100_000), int),
    },
    "testing": {"fault_injection": ("fault_injection", _boolean, bool)},
    "systemd": {
        "heartbeat_timeout_s": ("watchdog_heartbeat_timeout", _number(0.02, 60.0), float),
        "stale_bus_s": ("watchdog_stale_bus", _number(0.05, 600.0), float),
        "overrun_storm_fraction": ("watchdog_overrun_storm", _number(0.0, 1.0), float),
    },
    "security": {
        "server_secret_key": ("curve_secret_key", _string, str),
        "authorized_clients": ("curve_authorized_clients", _string, str),
    },
    "log": {
        "level": ("log_level", _choice(LOG_LEVELS), str),
        "format": ("log_format", _choice(LOG_FORMATS), str),
    },
}


def parse_config(data: dict, where: str = "config") -> DaemonConfig:
    values = {}
    for section, table in data.items():
        keys = _KEYS.get(section)
        if keys is None:
            raise ConfigError(f"{where}: unknown section [{section}]; sections are {', '.join(_KEYS)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: {section}: expected a [{section}] table")
        for key, value in table.items():
            if key not in keys:
                raise ConfigError(f"{where}: {section}.{key}: unknown key; keys are {', '.join(keys)}")
            name, check, convert = keys[key]
            problem = check(value)
            if problem:
                raise ConfigError(f"{where}: {section}.{key}: {problem}, got {value!r}")
            values[name] = convert(value)
    cfg = DaemonConfig(**values)
    # Paths are relative to the config file, so a config and its robot and keys travel together.
    base = Path(where).parent if where != "config" else Path(".")
    for name in ("robot_description", "curve_secret_key", "curve_authorized_clients"):
        if getattr(cfg, name) is not None:
            cfg = replace(cfg, **{name: str(base / getattr(cfg, name))})
    return cfg  # cross-field check() runs after the command-line overrides




def load_config(path: str | Path | None) -> DaemonConfig:
    if path is None:
        return DaemonConfig()
    return parse_config(load_toml(path, ConfigError), str(path))
