"""Where the daemon listens and where its clients look: addresses, policy, socket files.

A robot that walks on command must not be reachable from the network by accident, so only
`ipc://` paths and loopback `tcp://` addresses are accepted unless the operator says
`--allow-remote` (and then should use an SSH tunnel or CURVE; reference section 3.1).

The daemon binds in its runtime directory (`runtime_dir`); a client that is given no address
takes the first of its own runtime directory and the system service's (/run/scarabd) that
holds a command socket (`client_endpoints`, pure). The daemon removes the socket files it
bound when it exits (`SocketFile`), so a missing file means "not running", said at once.
"""
from __future__ import annotations

import ipaddress
import os
import socket
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

IPC_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux
LOOPBACK_NAMES = ("localhost", "ip6-localhost")
SERVICE_RUNTIME_DIR = Path("/run/scarabd")  # systemd/scarabd.service: RuntimeDirectory=scarabd
COMMAND_SOCKET, TELEMETRY_SOCKET = "command.ipc", "telemetry.ipc"
ENV_COMMAND, ENV_TELEMETRY = "SCARABD_COMMAND", "SCARABD_TELEMETRY"


class EndpointError(ValueError):
    """An address the daemon will not bind; the message says why and what to do."""


def runtime_dir(env: Mapping[str, str] | None = None) -> Path:
    """systemd's RuntimeDirectory=, else $XDG_RUNTIME_DIR/scarabd, else /tmp/scarabd-UID."""
    env = os.environ if env is None else env
    if env.get("RUNTIME_DIRECTORY"):
        return Path(env["RUNTIME_DIRECTORY"].split(":")[0])
    if env.get("XDG_RUNTIME_DIR"):
        return Path(env["XDG_RUNTIME_DIR"]) / "scarabd"
    return Path(f"/tmp/scarabd-{os.getuid()}")


def default_command_endpoint() -> str:
    return f"ipc://{runtime_dir() / COMMAND_SOCKET}"


def default_telemetry_endpoint() -> str:
    return f"ipc://{runtime_dir() / TELEMETRY_SOCKET}"


# --- where a client looks ----------------------------------------------------------------------


@dataclass(frozen=True)
class ClientEndpoints:
    """The addresses a client uses, and where it looked for those it was not given."""

    command: str
    telemetry: str
    searched: tuple[Path, ...]  # the runtime directories looked in, in order
    found: Path | None  # the first of them holding a command socket
    looked_up: frozenset[str]  # which of "command", "telemetry" came from the search

    def not_running(self, which: str = "command") -> str | None:
        """For an address that was looked up and found nowhere: the one line saying so."""
        if which not in self.looked_up or self.found is not None:
            return None
        name = COMMAND_SOCKET if which == "command" else TELEMETRY_SOCKET
        places = " nor at ".join(str(d / name) for d in self.searched)
        return f"scarabd is not running (no socket at {places})"


def socket_present(path: Path) -> bool:
    """A socket file is there, or may be: a directory we cannot look into (the service's, for
    someone not in its group) counts, so that the client names the problem instead of
    silently looking elsewhere."""
    try:
        return path.exists()
    except PermissionError:
        return True


def search_dirs(env: Mapping[str, str] | None = None) -> tuple[Path, ...]:
    """Where a client looks, in order: its own runtime directory, then the system service's."""
    own = runtime_dir(env)
    return (own,) if own == SERVICE_RUNTIME_DIR else (own, SERVICE_RUNTIME_DIR)


def client_endpoints(command: str | None = None, telemetry: str | None = None,
                     env: Mapping[str, str] | None = None,
                     exists: Callable[[Path], bool] = socket_present) -> ClientEndpoints:
    """Each address: the option, else $SCARABD_COMMAND / $SCARABD_TELEMETRY, else the socket in
    the first of `search_dirs` that holds a command socket, else in the first of them (the
    client's own: where a daemon it starts binds). Both are looked up in the same directory, as
    a daemon binds both there. Pure but for `exists`."""
    env = os.environ if env is None else env
    given = {"command": command or env.get(ENV_COMMAND) or None,
             "telemetry": telemetry or env.get(ENV_TELEMETRY) or None}
    looked_up = frozenset(k for k, v in given.items() if v is None)
    dirs = search_dirs(env)
    found = next((d for d in dirs if exists(d / COMMAND_SOCKET)), None) if looked_up else None
    where = found or dirs[0]
    return ClientEndpoints(given["command"] or f"ipc://{where / COMMAND_SOCKET}",
                           given["telemetry"] or f"ipc://{where / TELEMETRY_SOCKET}",
                           dirs if looked_up else (), found, looked_up)


# --- what the daemon binds ----------------------------------------------------------------------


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


def ipc_problem(address: str) -> str | None:
    """Why a client cannot reach a daemon at an ipc:// address, known at once, in one line; None
    when something listens there (or the address is not an ipc path). Connects a plain Unix
    socket and closes it: a listener sees a peer that leaves before its handshake."""
    path = ipc_path(address)
    if path is None:
        return None
    denied = (f"{path}: permission denied (the service's sockets are for group scarab: "
              "sudo usermod -aG scarab $USER, then log in again)")
    try:
        if not stat.S_ISSOCK(path.stat().st_mode):
            return f"{path} is not a socket"
    except FileNotFoundError:
        return f"scarabd is not running (no socket at {path})"
    except PermissionError:
        return denied
    except OSError:
        return None  # let the client try and report what it sees
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)  # a full listen backlog would block a connect
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:
        return (f"scarabd is not running (nothing listens at {path}: a daemon that did not exit "
                "cleanly left it; remove the file)")
    except PermissionError:
        return denied
    except OSError:
        return None
    finally:
        probe.close()
    return None


# --- the daemon's socket files ----------------------------------------------------------------------


@dataclass(frozen=True)
class SocketFile:
    """An ipc socket file this process bound: removed at exit only if it is still that file
    (a later daemon may have bound the same path; its file may even reuse the inode number,
    not the change time)."""

    path: Path
    identity: tuple[int, int, int]  # st_dev, st_ino, st_ctime_ns

    @classmethod
    def bound(cls, address: str) -> "SocketFile | None":
        """Call right after binding `address`; None for an address with no file."""
        path = ipc_path(address)
        if path is None:
            return None
        return cls(path, cls._identity(path))

    @staticmethod
    def _identity(path: Path) -> tuple[int, int, int]:
        st = path.stat()
        return st.st_dev, st.st_ino, st.st_ctime_ns

    def remove(self) -> bool:
        """Unlink the file unless it is gone or another process's by now; True if removed."""
        try:
            if self._identity(self.path) != self.identity:
                return False
            self.path.unlink()
        except FileNotFoundError:
            return False
        return True
