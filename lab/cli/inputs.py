"""What the `scarab` subcommands share: reading a log and checking an output path, each a
UserError (one line, exit 2) on bad input."""
from __future__ import annotations

from pathlib import Path

from scarabd.cliutil import UserError


def read_log(path: str):
    from lab.logio import LogFormatError, read_log as read

    try:
        return read(path)
    except LogFormatError as exc:
        raise UserError(str(exc)) from None


def check_output(path: str | None, what: str) -> None:
    if path is None:
        return
    parent = Path(path).parent
    if not parent.is_dir():
        raise UserError(f"{what} {path}: directory {parent} does not exist")
