"""scarabctl and scarabd as a newcomer meets them: connection options before or after the
subcommand, keygen into a folder that does not exist yet, "not running" said at once after a
clean exit, a hint about CURVE keys, and --help that gives every default."""
from __future__ import annotations

import argparse
import socket
import stat

import pytest

from scarabd.ctl import main as scarabctl
from scarabd.ctl import parse_args

ENV: dict[str, str] = {"XDG_RUNTIME_DIR": "/run/user/1000"}  # parse_args reads this, not the caller's


def test_connection_options_mean_the_same_before_and_after_the_subcommand():
    keys = ["--server-key", "server.key", "--client-key", "laptop.key_secret"]
    before = parse_args([*keys, "record", "--mcap", "walk.mcap"], ENV)
    after = parse_args(["record", "--mcap", "walk.mcap", *keys], ENV)
    for a in (before, after):
        assert (a.server_key, a.client_key, a.mcap) == ("server.key", "laptop.key_secret", "walk.mcap")
    plain = parse_args(["record", "--mcap", "walk.mcap"], ENV)
    assert (plain.server_key, plain.client_key, plain.timeout, plain.retries) == (None, None, 0.5, 3)
    a = parse_args(["-c", "ipc:///a/c.ipc", "--timeout", "2", "status", "-c", "ipc:///b/c.ipc", "--retries", "5"], ENV)
    assert (a.command_endpoint, a.timeout, a.retries) == ("ipc:///b/c.ipc", 2.0, 5)  # the later one counts
    assert parse_args(["status"], ENV).command_endpoint == "ipc:///run/user/1000/scarabd/command.ipc"


@pytest.mark.parametrize("argv", [["--timeout", "0", "status"], ["status", "--retries", "0"]])
def test_impossible_connection_options_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(argv, ENV)
    assert exc.value.code == 2 and "must be" in capsys.readouterr().err


def test_keygen_makes_a_missing_key_folder_private_and_says_so(tmp_path, capsys, error_line):
    folder = tmp_path / "home" / ".config" / "scarabd"
    assert scarabctl(["keygen", str(folder), "--name", "laptop"]) == 0
    out = capsys.readouterr().out
    assert f"created {folder} (mode 0700)" in out and "laptop.key_secret" in out
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert (folder / "laptop.key").is_file() and (folder / "laptop.key_secret").is_file()
    assert scarabctl(["keygen", str(folder), "--name", "phone"]) == 0  # there now: nothing to create
    assert "created" not in capsys.readouterr().out
    (tmp_path / "file").write_text("")
    assert scarabctl(["keygen", str(tmp_path / "file")]) == 2
    assert error_line() == f"scarabctl: {tmp_path / 'file'}: not a directory"
    assert scarabctl(["keygen", str(tmp_path / "never"), "--name", "../x"]) == 2
    assert "key name" in error_line() and not (tmp_path / "never").exists()  # no folder for a bad name


def test_a_daemon_that_exits_cleanly_takes_its_sockets_with_it(start_daemon, tmp_path, capsys):
    d = start_daemon(hal="mock")
    assert sorted(p.name for p in tmp_path.glob("*.ipc")) == ["command.ipc", "telemetry.ipc"]
    assert d.ctl("shutdown").returncode == 0
    assert d.proc.wait(30) == 0
    assert list(tmp_path.glob("*.ipc")) == []
    # so the next scarabctl knows at once, from the missing file, instead of after its retries
    assert scarabctl(["-c", d.command, "-t", d.telemetry, "status"]) == 1
    assert capsys.readouterr().err == f"scarabctl: scarabd is not running (no socket at {tmp_path}/command.ipc)\n"
    assert scarabctl(["-c", d.command, "-t", d.telemetry, "telemetry"]) == 1
    assert f"no socket at {tmp_path}/telemetry.ipc" in capsys.readouterr().err


def test_no_reply_without_keys_mentions_that_the_daemon_may_want_curve_keys(error_line):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert scarabctl(["-c", f"tcp://127.0.0.1:{port}", "--timeout", "0.1", "--retries", "1", "stand"]) == 1
    line = error_line()
    assert "no reply" in line and "is it running?" in line and "--server-key/--client-key" in line


# --- --help gives every default -------------------------------------------------------------------------


def _help_entries(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each option's entry in `parser`'s --help, by its first option string, whitespace folded."""
    entries, current = {}, None
    for line in parser.format_help().splitlines():
        if line.startswith("  -"):
            current = line.split()[0].rstrip(",")
            entries[current] = line
        elif current is not None and line.startswith(" " * 6):
            entries[current] += " " + line
        else:
            current = None
    return {k: " ".join(v.split()) for k, v in entries.items()}


def _valued_options(parser: argparse.ArgumentParser) -> list[str]:
    return [a.option_strings[0] for a in parser._actions if a.option_strings and a.nargs != 0]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _parsers():
    from scarabd.ctl import build_parser
    from scarabd.daemon_main import build_parser as scarabd_parser
    from scarabd.recorder import build_parser as recorder_parser

    yield "scarabd", scarabd_parser()
    yield "scarabd-recorder", recorder_parser()
    ctl = build_parser(ENV)
    yield "scarabctl", ctl
    for name, sub in _subparsers(ctl).items():
        yield f"scarabctl {name}", sub


def test_every_option_that_takes_a_value_states_its_default_in_help():
    seen = 0
    for name, parser in _parsers():
        entries = _help_entries(parser)
        for option in _valued_options(parser):
            if option == "--mcap":  # required: there is no default
                continue
            assert "default" in entries[option], f"{name} {option}: {entries[option]}"
            seen += 1
    assert seen > 40


def test_scarabctl_help_names_its_environment_and_the_endpoints_it_would_use():
    from scarabd.ctl import build_parser

    text = build_parser(ENV).format_help()
    for variable in ("SCARABD_COMMAND", "SCARABD_TELEMETRY", "SCARABD_SERVER_KEY", "SCARABD_CLIENT_KEY"):
        assert variable in text
    assert "now: ipc:///run/user/1000/scarabd/command.ipc" in text and "/run/scarabd" in text
