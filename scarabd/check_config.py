"""`scarabd --check-config`: is this configuration usable? Exit 0 (yes) or 2 (no), nothing opened.

For `ExecStartPre=` and for the operator after editing /etc/scarabd/config.toml: it loads and
validates what the daemon would load at start-up (the config itself is already parsed and
cross-checked by the caller), without binding a socket, opening a serial port or starting a
thread. Serial ports are checked for existence and access only.
"""
from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

from scarabd.config import ConfigError, DaemonConfig, build_estimator


def _check_port(bus: str, path: str) -> None:
    p = Path(path)
    try:
        mode = p.stat().st_mode  # follows the udev symlink (/dev/scarab-<bus>)
    except OSError as exc:
        raise ConfigError(f"bus {bus}: serial port {path}: {exc.strerror} (adapter unplugged, or no udev "
                          "rule for it? see systemd/README.md)") from None
    if not stat.S_ISCHR(mode):
        raise ConfigError(f"bus {bus}: {path} is not a character device")
    if not os.access(p, os.R_OK | os.W_OK):
        raise ConfigError(f"bus {bus}: {path}: permission denied (is this user in the dialout group?)")


def check(cfg: DaemonConfig) -> list[str]:
    """Raise ConfigError (ValueError) at the first problem; else lines describing what was checked."""
    from gait.robot import load_robot

    robot = load_robot(cfg.robot_description)
    done = [f"robot {cfg.robot_description or 'SCARAB (packaged)'}: {len(robot.legs)} legs, "
            f"buses {', '.join(b.name for b in robot.buses)}"]
    build_estimator(cfg.estimator, robot)  # reads and validates the model file, if any
    policy = cfg.guard_policy()
    done.append(f"estimator {cfg.estimator} (guard: {policy.k} of {policy.n} updates over "
                f"{policy.budget_ns / 1e3:g} us, or one over {policy.hard_ns / 1e3:g} us, fall back)")
    if cfg.hal == "dynamixel":
        ports = dict(cfg.ports or {b.name: b.port for b in robot.buses})
        unknown = set(ports) - {b.name for b in robot.buses}
        if unknown:
            raise ConfigError(f"ports: unknown bus {sorted(unknown)}; the robot has {[b.name for b in robot.buses]}")
        for bus, path in sorted(ports.items()):
            _check_port(bus, path)
        done.append("serial ports " + ", ".join(f"{b}={p}" for b, p in sorted(ports.items())))
    elif cfg.hal == "emulator":
        done.append(f"hal emulator (no serial ports; the world {'in its own' if cfg.emulator_process else 'in this'} process)")
    else:
        done.append(f"hal {cfg.hal} (no serial ports)")
    if cfg.curve:
        from scarabd.security import load_curve_server

        server = load_curve_server(cfg.curve_secret_key, cfg.curve_authorized_clients)
        done.append(f"CURVE: server key {cfg.curve_secret_key}, {len(server.clients)} authorized client(s)")
    else:
        done.append("CURVE off (loopback/ipc endpoints only)")
    done.append(f"endpoints {cfg.command_endpoint}, {cfg.telemetry_endpoint}")
    return done


def check_config(cfg: DaemonConfig, out=None, err=None) -> int:
    out, err = out or sys.stdout, err or sys.stderr  # looked up now: tests swap the streams
    try:
        lines = check(cfg)
    except (ValueError, OSError) as exc:  # ConfigError, RobotConfigError, a model file's error
        print(f"scarabd: {exc}".splitlines()[0], file=err)
        return 2
    for line in lines:
        print(f"ok  {line}", file=out)
    print("scarabd: configuration OK", file=out)
    return 0
