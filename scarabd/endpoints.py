"""Where the daemon listens: default addresses and the loopback-only binding policy.

A robot that walks on command must not be reachable from the network by accident, so only
`ipc://` paths and loopback `tcp://` addresses are accepted unless the operator says
`--allow-remote` (and then should use an SSH tunnel or CURVE; reference section 3.1).
"""
from __future__ import annotations

import ipaddress
import os
from pathlib import Path

IPC_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux
LOOPBACK_NAMES = ("localhost", "ip6-localhost")


class EndpointError(ValueError):
    """An address the daemon will not bind; the message says why and what to do."""


def runtime_dir() -> Path:
    """systemd's RuntimeDirectory=, else $XDG_RUNTIME_DIR/scarabd, else /tmp/scarabd-UID."""
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "scarabd"
    return Path(f"/tmp/scarabd-{os.getuid()}")


def default_command_endpoint() -> str:
    return f"ipc://{runtime_dir() / 'command.ipc'}"


def default_telemetry_endpoint() -> str:
    return f"ipc://{runtime_dir() / 'telemetry.ipc'}"


def is_local(address: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback address (127.0.0.0/8, ::1)."""
    scheme, sep, rest = address.partition("://")
    if not sep:
        return False
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False  # pgm, epgm, udp, ws...: multicast or network transports
    host = rest.rpartition(":")[0]
    if ";" in host:  # tcp://src;dst form: judge the address actually bound
        host = host.rpartition(";")[2]
    host = host.strip("[]")
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # '*', an interface name or a host name: may be reachable from outside


def check_endpoint(address: str, *, allow_remote: bool, what: str = "endpoint") -> str:
    """Validate an address to bind; returns it unchanged or raises EndpointError."""
    if not isinstance(address, str) or "://" not in address:
        raise EndpointError(f"{what} {address!r}: expected TRANSPORT://ADDRESS (ipc://PATH or tcp://127.0.0.1:PORT)")
    scheme, _, rest = address.partition("://")
    if not rest:
        raise EndpointError(f"{what} {address!r}: empty address after {scheme}://")
    if scheme == "ipc" and len(rest.encode()) > IPC_PATH_MAX:
        raise EndpointError(f"{what} {address!r}: ipc path longer than {IPC_PATH_MAX} bytes")
    if scheme == "tcp":
        port = rest.rpartition(":")[2]
        if not (port.isdigit() and 0 < int(port) < 65536) and port != "*":
            raise EndpointError(f"{what} {address!r}: expected tcp://HOST:PORT with a port 1-65535")
    if not is_local(address) and not allow_remote:
        raise EndpointError(
            f"{what} {address!r} is not loopback or ipc; refusing to expose the robot on the "
            "network (pass --allow-remote to bind it anyway)"
        )
    return address


def prepare_ipc(address: str) -> None:
    """Create the directory of an ipc:// path (0750: the CLI's group may connect)."""
    scheme, _, path = address.partition("://")
    if scheme == "ipc" and not path.startswith("@"):  # '@' = abstract namespace, no file
        Path(path).parent.mkdir(mode=0o750, parents=True, exist_ok=True)


def ipc_path(address: str) -> Path | None:
    scheme, _, path = address.partition("://")
    if scheme == "ipc" and not path.startswith("@"):
        return Path(path)
    return None
