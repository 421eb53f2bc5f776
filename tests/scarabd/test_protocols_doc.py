"""docs/design/protocols.md lists the commands the daemon accepts (scarabd.commands.COMMANDS), each
with its arguments, and names every scarabctl subcommand: a command or an argument added to
the code and not to the page (or left on the page after it is gone) fails here."""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from scarabd.commands import BOOL, COMMANDS, NUMBER, REQUIRED
from scarabd.ctl import build_parser

DOC = Path(__file__).resolve().parents[2] / "docs" / "design" / "protocols.md"
SECTION = "### The commands"
ARG = re.compile(r"`(\w+)` (name|number|bool)( \(required\)| = ([^,]*))?")


def command_table(text: str) -> dict[str, tuple[list[tuple[str, str, str | None]], str]]:
    """cmd -> ([(argument, type, default text or None when required)], scarabctl cell), from
    the table under SECTION."""
    part = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in part.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        cmd = cells[0].strip("`")
        args = [(m[1], m[2], None if m[3] is None or "required" in m[3] else m[4].strip())
                for m in ARG.finditer(cells[1])]
        rows[cmd] = (args, cells[3] if len(cells) > 3 else "")
    return rows


def problems(text: str) -> list[str]:
    table = command_table(text)
    found = [f"{cmd}: accepted by the daemon, missing from {DOC.name}" for cmd in COMMANDS if cmd not in table]
    found += [f"{cmd}: in {DOC.name}, not a command the daemon accepts" for cmd in table if cmd not in COMMANDS]
    for cmd, spec in COMMANDS.items():
        if cmd not in table:
            continue
        documented = table[cmd][0]
        if [a for a, _, _ in documented] != [name for name, _, _ in spec]:
            found.append(f"{cmd}: arguments {[a for a, _, _ in documented]} documented, "
                         f"{[name for name, _, _ in spec]} accepted")
            continue
        for (name, kind, default), (_, doc_kind, doc_default) in zip(spec, documented):
            if doc_kind != kind:
                found.append(f"{cmd}.{name}: documented as {doc_kind}, is {kind}")
            if (default is REQUIRED) != (doc_default is None):
                found.append(f"{cmd}.{name}: required is {default is REQUIRED} in the code, not so documented")
            elif default is not REQUIRED and default is not None:
                want = str(default).lower() if kind is BOOL else f"{default:g}" if kind is NUMBER else str(default)
                if not doc_default.startswith(want):
                    found.append(f"{cmd}.{name}: default {want} in the code, {doc_default!r} documented")
    return found


def scarabctl_subcommands() -> list[str]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return list(sub.choices)


def test_every_command_the_daemon_accepts_is_documented_with_its_arguments():
    assert problems(DOC.read_text()) == []


def test_every_scarabctl_subcommand_is_named_on_the_page():
    part = DOC.read_text().split(SECTION, 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`([a-z-]+)", part))
    assert [name for name in scarabctl_subcommands() if name not in named] == []
    assert {"calibrate", "view", "record"} <= named


def test_the_check_sees_a_missing_command_an_extra_one_and_a_changed_argument():
    text = DOC.read_text()
    lines = text.splitlines(keepends=True)
    without = "".join(x for x in lines if not x.startswith("| `calibrate` |"))
    assert problems(without) == ["calibrate: accepted by the daemon, missing from protocols.md"]
    extra = text.replace("\n| `shutdown` |", "\n| `reboot` | | | |\n| `shutdown` |", 1)
    assert problems(extra) == ["reboot: in protocols.md, not a command the daemon accepts"]
    changed = text.replace("`swings` number = 30", "`swings` number = 20")
    assert problems(changed) == ["calibrate.swings: default 30 in the code, '20 (10-200)' documented"]
    renamed = text.replace("`on_stand` bool", "`stand` bool")
    assert len(problems(renamed)) == 1 and "calibrate: arguments" in problems(renamed)[0]
