"""ZeroMQ CURVE for scarabd: key pairs, loading them safely, and who may connect.

Keys are ZeroMQ certificates (ZPL text, as czmq and pyzmq's `zmq.auth`): `NAME.key` public,
`NAME.key_secret` secret (mode 0600); `scarabctl keygen DIR --name NAME` writes both. A ZAP
handler rejects every client key not in `[security] authorized_clients`. Key files are parsed as
text here (never evaluated or unpickled); a malformed file, a secret readable by other users or
an empty client directory is a KeyFileError naming the file.

Files, loading and the ZAP handler: docs/design/security.md.
"""
from __future__ import annotations

import datetime
import os
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

import zmq
from zmq.utils import z85


class KeyFileError(ValueError):
    """A key or key directory that cannot be used; the message names the file. (A ValueError,
    like scarabd.config.ConfigError, so the daemon reports it as a configuration mistake; not
    imported from there so that scarabctl starts without loading the controller.)"""


Z85_KEY_LEN = 40  # a 32-byte Curve25519 key in Z85
PUBLIC_SUFFIX, SECRET_SUFFIX = ".key", ".key_secret"


@dataclass(frozen=True)
class KeyPair:
    public: bytes  # Z85
    secret: bytes | None  # Z85; None for a public certificate


# --- writing -------------------------------------------------------------------------------------


def _certificate_text(public: bytes, secret: bytes | None, name: str) -> str:
    kind = "**Secret**" if secret else "Public"
    lines = [
        f"#   ****  Generated on {datetime.datetime.now():%Y-%m-%d %H:%M:%S} by scarabctl keygen  ****",
        f"#   ZeroMQ CURVE {kind} Certificate",
        "#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions." if secret
        else "#   Copy this file into the daemon's authorized_clients directory to let its owner in.",
        "",
        "metadata",
        f'    name = "{name}"',
        "curve",
        f'    public-key = "{public.decode()}"',
    ]
    if secret:
        lines.append(f'    secret-key = "{secret.decode()}"')
    return "\n".join(lines) + "\n"


def _write_new(path: Path, text: str, mode: int) -> None:
    """Create with the final mode from the first byte (O_EXCL: never overwrite a key)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have removed bits we want (0644 for the public part)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def check_key_name(name: str) -> None:
    """KeyFileError unless `name` is a plain file name stem."""
    if not name or "/" in name or name.startswith(".") or not all(c.isalnum() or c in "-_." for c in name):
        raise KeyFileError(f"key name {name!r}: use letters, digits, '-', '_' or '.' (a file name, no path)")


def make_key_directory(directory: str | Path) -> bool:
    """Create a missing key directory (parents as `mkdir -p` would, the directory itself 0700:
    it holds secrets); True if it was created. KeyFileError if it cannot be."""
    directory = Path(directory)
    if directory.is_dir():
        return False
    if directory.exists():
        raise KeyFileError(f"{directory}: not a directory")
    try:
        directory.mkdir(mode=0o700, parents=True)
        directory.chmod(0o700)  # whatever the umask took away or left
    except OSError as exc:
        raise KeyFileError(f"{directory}: cannot create the key directory: {exc.strerror}") from None
    return True


def generate_keypair(directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write NAME.key (0644) and NAME.key_secret (0600) into `directory`; returns their paths.
    Raises KeyFileError if the name is not a plain file name or a file already exists."""
    check_key_name(name)
    directory = Path(directory)
    if not directory.is_dir():
        raise KeyFileError(f"{directory}: not a directory")
    public_path, secret_path = directory / f"{name}{PUBLIC_SUFFIX}", directory / f"{name}{SECRET_SUFFIX}"
    for p in (public_path, secret_path):
        if p.exists():
            raise KeyFileError(f"{p}: already exists; keys are never overwritten (remove it first)")
    public, secret = zmq.curve_keypair()
    try:
        _write_new(secret_path, _certificate_text(public, secret, name), 0o600)
        _write_new(public_path, _certificate_text(public, None, name), 0o644)
    except OSError as exc:
        for p in (secret_path, public_path):  # no half a key pair left behind
            p.unlink(missing_ok=True)
        raise KeyFileError(f"{directory}: cannot write keys: {exc.strerror}") from None
    return public_path, secret_path


# --- reading -------------------------------------------------------------------------------------


def _valid_key(value: bytes) -> bool:
    if len(value) != Z85_KEY_LEN:
        return False
    try:
        z85.decode(value)
    except (ValueError, KeyError, IndexError, OverflowError, struct.error):
        return False
    return True


def read_certificate(path: str | Path) -> KeyPair:
    """Parse a certificate file; KeyFileError with the file name for anything wrong."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key: {exc.strerror}") from None
    if len(data) > 64 * 1024:
        raise KeyFileError(f"{path}: not a ZeroMQ certificate (too large)")
    found: dict[bytes, bytes] = {}
    for line in data.splitlines():
        line = line.strip()
        if line.startswith(b"#"):
            continue
        key, sep, value = line.partition(b"=")
        key = key.strip()
        if sep and key in (b"public-key", b"secret-key"):
            found[key] = value.strip(b" \t'\"")
    public, secret = found.get(b"public-key"), found.get(b"secret-key")
    if public is None:
        raise KeyFileError(f"{path}: not a ZeroMQ certificate (no public-key line; make keys with scarabctl keygen)")
    for what, value in (("public-key", public), ("secret-key", secret)):
        if value is not None and not _valid_key(value):
            raise KeyFileError(f"{path}: {what} is not a {Z85_KEY_LEN}-character Z85 key")
    if secret is not None and zmq.curve_public(secret) != public:
        raise KeyFileError(f"{path}: secret-key does not belong to its public-key")
    return KeyPair(public, secret)


def load_secret_key(path: str | Path) -> KeyPair:
    """A secret certificate that only its owner can read (the daemon's, or a client's)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{path}: secret key is accessible by other users (mode {stat.S_IMODE(mode):04o}); "
                          f"chmod 600 {path}")
    pair = read_certificate(path)
    if pair.secret is None:
        raise KeyFileError(f"{path}: has no secret-key (that is a public certificate; use the {SECRET_SUFFIX} file)")
    return pair


def client_curve(server_key: str | None, client_key: str | None):
    """A client's CURVE keys from key files (flags, else $SCARABD_SERVER_KEY / $SCARABD_CLIENT_KEY):
    (client KeyPair, server public key), or None when neither is given; KeyFileError."""
    server = server_key or os.environ.get("SCARABD_SERVER_KEY")
    client = client_key or os.environ.get("SCARABD_CLIENT_KEY")
    if server is None and client is None:
        return None
    if server is None or client is None:
        raise KeyFileError("CURVE needs both --server-key (the daemon's .key) and --client-key (your .key_secret)")
    return load_secret_key(client), load_public_key(server)


def load_public_key(path: str | Path) -> bytes:
    return read_certificate(path).public


def load_authorized_clients(directory: str | Path) -> frozenset[bytes]:
    """The public keys of every `*.key` file in the directory (czmq's convention)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise KeyFileError(f"{directory}: authorized_clients is not a directory")
    keys = frozenset(load_public_key(p) for p in sorted(directory.glob(f"*{PUBLIC_SUFFIX}")))
    if not keys:
        raise KeyFileError(f"{directory}: no client keys (*{PUBLIC_SUFFIX}); nobody could connect. "
                          "Copy a client's .key file there (scarabctl keygen makes one)")
    return keys


@dataclass(frozen=True)
class CurveServer:
    """Everything the daemon needs to run its sockets under CURVE, loaded and checked."""

    keys: KeyPair
    clients: frozenset[bytes]


def load_curve_server(secret_key: str, authorized_clients: str) -> CurveServer:
    return CurveServer(load_secret_key(secret_key), load_authorized_clients(authorized_clients))


# --- sockets -------------------------------------------------------------------------------------


class _AllowList:
    """ZAP callback (zmq.auth): accept the listed client keys, report the others."""

    def __init__(self, clients: frozenset[bytes], on_reject=None):
        self.clients = clients
        self.on_reject = on_reject
        self.rejected = 0

    def callback(self, domain: str, key: bytes) -> bool:
        if key in self.clients:
            return True
        self.rejected += 1
        if self.on_reject is not None:
            self.on_reject(key)
        return False


def start_authenticator(ctx: zmq.Context, server: CurveServer, on_reject=None):
    """Start a ZAP handler on `ctx` (sockets with curve_server on this context consult it).
    Returns (authenticator, allow list); stop the authenticator before terminating ctx."""
    from zmq.auth.thread import ThreadAuthenticator

    # The server's own key is let in too: a second daemon probing for a running one uses it.
    allow = _AllowList(server.clients | {server.keys.public}, on_reject)
    auth = ThreadAuthenticator(ctx)
    auth.start()
    auth.configure_curve_callback("*", credentials_provider=allow)
    return auth, allow


def make_curve_server(sock: zmq.Socket, server: CurveServer) -> None:
    """Before bind: this socket only talks CURVE with its secret key."""
    sock.curve_secretkey = server.keys.secret
    sock.curve_publickey = server.keys.public
    sock.curve_server = True


def make_curve_client(sock: zmq.Socket, client: KeyPair, server_public: bytes) -> None:
    """Before connect. Per pyzmq #1706, a client always needs its own key pair."""
    sock.curve_secretkey = client.secret
    sock.curve_publickey = client.public
    sock.curve_serverkey = server_public
