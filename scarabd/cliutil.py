"""Shared command-line plumbing: one-line errors with exit 2, atomic outputs, progress, help
that states defaults."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from hal import files


class UserError(Exception):
    """A mistake in the user's input: reported as one line on stderr, exit status 2."""


def _shows_a_default(action: argparse.Action) -> bool:
    """An option that takes a value and has a default worth printing (not None, not empty)."""
    return (bool(action.option_strings) and action.nargs != 0
            and action.default is not argparse.SUPPRESS and action.default not in (None, [], ()))


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help that gives every option's default: "(default: X)" is appended to an option that
    takes a value, unless its help already says what the default is (the word "default") or
    the default is None (then the help says what leaving it out means). Flags get none: off.
    Descriptions and epilogs keep their line breaks."""

    def _get_help_string(self, action):
        text = action.help or ""
        if not _shows_a_default(action) or "default" in text:
            return text
        return text + " (default: %(default)s)"


class DefaultsArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose --help, and its subcommands' (add_subparsers makes them of the
    parser's own class), gives the defaults (DefaultsHelpFormatter)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        if action.help is None and _shows_a_default(action):
            action.help = "default: %(default)s"  # argparse shows no help line for an option without help
        return action


def check_output_path(path: str | Path | None) -> None:
    """Fail before the work, not after it, when an output cannot be written."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UserError(f"{path}: directory {parent} is not writable")


def write_json_atomic(path: str | Path, data: dict) -> None:
    """Write JSON through a temporary file and a rename, so no partial file is ever left."""
    # Serialised first: data that is not JSON leaves no file behind and touches none.
    write_text_atomic(path, json.dumps(data, indent=2, allow_nan=False, default=_plain) + "\n")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write text whole or not at all (hal.files: a temporary file beside it, fsynced, renamed,
    the folder fsynced), with the permissions a plain open() would give it."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise UserError(f"{path}: directory {path.parent} does not exist")
    files.write_text_atomic(path, text)


def _plain(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class Progress:
    """A bar on a terminal, a line every few seconds otherwise (the first after `every` s: a
    job that ends sooner prints nothing)."""

    def __init__(self, label: str, stream=None, every: float = 5.0):
        stream = stream or sys.stderr  # looked up now: the caller may have redirected it
        self.label, self.stream, self.every = label, stream, every
        self.tty = stream.isatty()
        self._last = time.monotonic()

    def __call__(self, fraction: float) -> None:
        now = time.monotonic()
        if self.tty:
            n = int(30 * fraction)
            self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:3.0f}%")
            self.stream.flush()
        elif now - self._last >= self.every:
            self.stream.write(f"{self.label}: {100 * fraction:.0f}%\n")
            self.stream.flush()
            self._last = now

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
