"""TOML files read into plain dicts, every failure one line naming the file and the problem.

Callers pass their own ValueError subclass (`RobotConfigError`, `ConfigError`, ...) so each
keeps its error type while the wording stays the same everywhere.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def parse_toml(text: str, where: str, error: type[ValueError] = ValueError) -> dict[str, Any]:
    """`text` parsed; `error("<where>: not valid TOML: ...")` if it does not parse."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: not valid TOML: {exc}") from None


def load_toml(path: str | Path, error: type[ValueError] = ValueError) -> dict[str, Any]:
    """The file at `path` parsed; `error("<path>: cannot read: ...")` or the parse error."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror}") from None
    return parse_toml(text, str(path), error)
