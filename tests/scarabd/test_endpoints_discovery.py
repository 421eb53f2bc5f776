"""Where scarabctl looks for the daemon (scarabd.endpoints.client_endpoints, pure: the file
system is a set of paths here), what it says when nothing is there, and the socket files a
daemon removes at exit."""
from __future__ import annotations

import socket
from pathlib import Path

import pytest

from scarabd import endpoints
from scarabd.endpoints import SERVICE_RUNTIME_DIR, SocketFile, client_endpoints, ipc_problem

OWN = Path("/run/user/1000/scarabd")
ENV = {"XDG_RUNTIME_DIR": "/run/user/1000"}


def _with(*paths: Path):
    present = set(paths)
    return lambda p: p in present


def test_the_own_runtime_dir_first_then_the_service_then_the_own_again():
    e = client_endpoints(env=ENV, exists=_with(OWN / "command.ipc", SERVICE_RUNTIME_DIR / "command.ipc"))
    assert (e.command, e.telemetry) == (f"ipc://{OWN}/command.ipc", f"ipc://{OWN}/telemetry.ipc")
    e = client_endpoints(env=ENV, exists=_with(SERVICE_RUNTIME_DIR / "command.ipc"))
    assert (e.command, e.telemetry) == ("ipc:///run/scarabd/command.ipc", "ipc:///run/scarabd/telemetry.ipc")
    assert e.not_running() is None
    e = client_endpoints(env=ENV, exists=_with())
    assert e.command == f"ipc://{OWN}/command.ipc"  # where a daemon this user starts would bind
    assert e.searched == (OWN, SERVICE_RUNTIME_DIR)
    assert e.not_running() == (f"scarabd is not running (no socket at {OWN}/command.ipc "
                               "nor at /run/scarabd/command.ipc)")
    assert "telemetry.ipc nor at /run/scarabd/telemetry.ipc" in e.not_running("telemetry")


def test_options_then_environment_win_over_the_search():
    service = _with(SERVICE_RUNTIME_DIR / "command.ipc")
    e = client_endpoints("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556", env=ENV, exists=service)
    assert (e.command, e.telemetry, e.searched) == ("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556", ())
    assert e.not_running() is None and e.not_running("telemetry") is None
    env = {**ENV, "SCARABD_COMMAND": "ipc:///elsewhere/c.ipc", "SCARABD_TELEMETRY": "ipc:///elsewhere/t.ipc"}
    assert client_endpoints(env=env, exists=service).command == "ipc:///elsewhere/c.ipc"
    assert client_endpoints("ipc:///mine.ipc", env=env, exists=service).command == "ipc:///mine.ipc"
    # Only the telemetry address given: the command one is still looked up, and only it can be missing.
    e = client_endpoints(telemetry="tcp://127.0.0.1:5556", env=ENV, exists=_with())
    assert e.not_running("telemetry") is None and e.not_running("command") is not None


def test_under_systemd_the_service_dir_is_the_own_one_and_looked_in_once():
    e = client_endpoints(env={"RUNTIME_DIRECTORY": "/run/scarabd"}, exists=_with())
    assert e.searched == (SERVICE_RUNTIME_DIR,)
    assert e.not_running() == "scarabd is not running (no socket at /run/scarabd/command.ipc)"


def test_no_xdg_runtime_dir_means_a_folder_per_user_in_tmp():
    assert client_endpoints(env={}, exists=_with()).searched[0] == Path(f"/tmp/scarabd-{endpoints.os.getuid()}")


def test_what_an_ipc_path_holds_is_said_without_waiting(tmp_path):
    path = tmp_path / "command.ipc"
    assert ipc_problem(f"ipc://{path}") == f"scarabd is not running (no socket at {path})"
    path.write_text("")
    assert ipc_problem(f"ipc://{path}") == f"{path} is not a socket"
    path.unlink()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))  # a socket file nobody listens on: what a killed daemon leaves
    stale.close()
    assert "nothing listens at" in ipc_problem(f"ipc://{path}")
    path.unlink()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as live:
        live.bind(str(path))
        live.listen()
        assert ipc_problem(f"ipc://{path}") is None
    assert ipc_problem("tcp://127.0.0.1:5555") is None  # not a file: only a reply tells


def test_a_socket_file_is_removed_only_while_it_is_still_the_one_bound(tmp_path):
    path = tmp_path / "command.ipc"

    def bind() -> SocketFile:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.bind(str(path))
        return SocketFile.bound(f"ipc://{path}")

    mine = bind()
    assert mine.remove() and not path.exists()
    assert not mine.remove()  # gone already: nothing to do
    mine = bind()
    path.rename(tmp_path / "kept.ipc")  # (kept: its inode stays taken, so the next file differs)
    theirs = bind()  # another daemon bound the same path since
    assert not mine.remove() and path.exists()
    assert theirs.remove()
    assert SocketFile.bound("tcp://127.0.0.1:5555") is None


@pytest.fixture
def service_dir(tmp_path, monkeypatch):
    """The fixtures' daemon binds tmp_path/command.ipc: let tmp_path stand in for /run/scarabd,
    and give this user an empty runtime directory of its own."""
    for name in ("RUNTIME_DIRECTORY", "SCARABD_COMMAND", "SCARABD_TELEMETRY", "SCARABD_SERVER_KEY",
                 "SCARABD_CLIENT_KEY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "user"))
    monkeypatch.setattr(endpoints, "SERVICE_RUNTIME_DIR", tmp_path)
    return tmp_path


def test_scarabctl_without_addresses_finds_the_service_daemon(service_dir, start_daemon, capsys):
    from scarabd.ctl import main

    assert main(["status"]) == 1  # nobody there yet
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"no socket at {service_dir}/user/scarabd/command.ipc nor at {service_dir}" in err
    start_daemon(hal="mock")
    assert main(["status"]) == 0, capsys.readouterr().err
    assert "lifecycle inactive" in capsys.readouterr().out
