"""The command lines of the user docs, and how the docs test treats each one.

A newcomer runs what the ```sh blocks of README.md, systemd/README.md and docs/*.md say, top
to bottom. `doc_lines` finds those lines (a `\\` continuation joins the next line; a block's
`NAME=value` lines carry over to the lines below them), and `plan` decides for each, from the
table `RULES`, whether the test runs it as written, runs only its `--help` (it takes minutes,
serves until stopped or reads the keyboard), or skips it with the reason (root, the robot's
systemd, another machine, the network). A line that needs a file only a deferred line makes is
deferred with it. `pointers_outside`, `relative_links` and `anchors` find what a reader of
the repository alone could not follow. Pure: markdown text in, plans and lists out;
tests/test_docs_commands.py does the running.
"""
from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from enum import Enum

FENCE = re.compile(r"^\s*```\s*(\S*)\s*$")
SHELL_FENCES = ("sh", "bash", "shell")
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=\S+$")
OPERATORS = (";", "&&", "||", "|")
# options whose value is a file or folder the command writes (a bare --json is a flag)
OUTPUT_OPTIONS = ("-o", "--output", "--json", "--csv", "--mcap", "--report", "--plots", "--plot")


class Kind(Enum):
    """What a documented line needs to run."""

    CHEAP = "cheap"  # seconds: run as written
    DAEMON = "daemon"  # talks to scarabd: run as written against a test daemon (--hal mock)
    SLOW = "slow"  # tens of seconds: as written in the slow test, --help in the fast one
    LONG = "long"  # minutes, serves until stopped, or interactive: --help only
    SKIP = "skip"  # cannot run here: the reason says why


class How(Enum):
    """What one test run does with a line."""

    AS_WRITTEN = "ran as written"
    HELP = "ran --help"
    SKIPPED = "skipped"


@dataclass(frozen=True)
class Rule:
    pattern: str  # re.search on the line's words, `.venv/bin/` and leading NAME=value dropped
    kind: Kind
    why: str


# First match wins; a line no rule matches is CHEAP. Durations: the README's "How long things take".
RULES = (
    Rule(r"^(sudo|systemctl|systemd-analyze|udevadm|usermod)\b", Kind.SKIP,
         "root or the robot's systemd/udev: an install step on the robot"),
    Rule(r"^(cat /sys/|ls -l /dev/)", Kind.SKIP, "reads the robot's USB serial adapters"),
    Rule(r"^scp\b", Kind.SKIP, "copies between the robot and a laptop"),
    Rule(r"^git (clone|-C \S+ checkout)\b", Kind.SKIP, "downloads from GitHub"),
    Rule(r"^make\b", Kind.LONG, "a make target: the demo, a walk or the test suite itself"),
    Rule(r"^scarabd\b", Kind.LONG, "the daemon serves until stopped"),
    Rule(r"^scarabctl\b.*\bteleop\b", Kind.LONG, "reads the keyboard"),
    Rule(r"^scarabctl\b.*\bview\b", Kind.LONG, "serves Foxglove until Ctrl-C"),
    Rule(r"^scarabctl\b.*\bcalibrate\b", Kind.LONG, "minutes, on a lifted robot (the docs' daemon is the mock)"),
    Rule(r"^scarabctl\b.*\bkeygen\b", Kind.CHEAP, "writes two key files"),
    Rule(r"^scarabctl\b", Kind.DAEMON, "talks to a running daemon"),
    Rule(r"^scarab emulate\b", Kind.LONG, "serves the emulated bus until Ctrl-C"),
    Rule(r"^scarab (walk|bench world)\b", Kind.SLOW, "a walk or the world benchmark: ~13 s"),
    Rule(r"^scarab (bench|experiment)\b", Kind.LONG, "a benchmark or an experiment: minutes"),
    Rule(r"^scarab realities (withheld|contact|detect)\b", Kind.LONG, "a suite in every reality: minutes to tens of minutes"),
    Rule(r"^scarab collect --dataset (?!T\d|triangle)", Kind.LONG,
         "a Table 3 dataset (~30 s) and the models trained on it (~1 min): kept out of the test suite"),
    Rule(r"^scarab train\b.*--kind (oe|recommended)\b", Kind.SLOW, "oe training: a fit of the free-run model"),
    Rule(r"^scarab gap\b", Kind.SLOW, "a diagnosis: 10-30 s"),
    Rule(r"^python -m lab\.gap\.(withheld|speed|bench_study|realdata_report)\b", Kind.LONG, "a study: minutes"),
)


@dataclass(frozen=True)
class DocLine:
    """One command line of a doc's ```sh block."""

    source: str  # "README.md:34"
    text: str  # as written, continuations joined
    prelude: tuple[str, ...] = ()  # the block's NAME=value lines above it


@dataclass(frozen=True)
class Step:
    """A line and what this run does with it: `shell` is the bash text to run (None: skipped)."""

    line: DocLine
    kind: Kind
    how: How
    why: str
    shell: str | None


def doc_lines(markdown: str, source: str) -> list[DocLine]:
    """The command lines of the ```sh blocks of one markdown file, in order."""
    lines, fence, prelude, pending, start = [], None, [], "", 0
    for number, raw in enumerate(markdown.splitlines(), 1):
        m = FENCE.match(raw)
        if m and fence is None:
            fence, prelude = m.group(1), []
            continue
        if m and not m.group(1):
            fence = None
            continue
        if fence not in SHELL_FENCES:
            continue
        if not pending:
            start = number
        text = (pending + " " + raw.strip()).strip() if pending else raw.strip()
        if text.endswith("\\"):
            pending = text[:-1].rstrip()
            continue
        pending = ""
        command = strip_comment(text)
        if not command:
            continue
        if ASSIGNMENT.match(command):
            prelude.append(command)
            continue
        lines.append(DocLine(f"{source}:{start}", text, tuple(prelude)))
    return lines


def strip_comment(text: str) -> str:
    """The line without its shell comment (a # outside quotes, at the start or after a space)."""
    quote = None
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or text[i - 1].isspace()):
            return text[:i].rstrip()
    return text.rstrip()


def words(text: str) -> list[str]:
    """Shell words of the line without its comment; ; && || | stand as words of their own."""
    spaced = re.sub(r"(;|&&|\|\||\|)", r" \1 ", strip_comment(text))
    return shlex.split(spaced)


def normalized(text: str) -> str:
    """The words the rules match: `.venv/bin/` dropped, leading NAME=value assignments dropped."""
    ws = [w.removeprefix(".venv/bin/") for w in words(text)]
    while ws and ASSIGNMENT.match(ws[0]):
        ws.pop(0)
    return " ".join(ws)


def classify(line: DocLine) -> Rule:
    """The first rule that matches the line (CHEAP when none does)."""
    key = normalized(line.text)
    for rule in RULES:
        if re.search(rule.pattern, key):
            return rule
    return Rule("", Kind.CHEAP, "seconds")


def is_compound(text: str) -> bool:
    """True when the line chains commands (; && || |) outside a $( ... )."""
    depth = 0
    for w in words(text):
        depth += w.count("$(")
        if depth == 0 and w in OPERATORS:
            return True
        depth -= w.count(")") if depth else 0
    return False


def options(text: str) -> list[str]:
    """The long options the line uses (`--json`, `--seconds`, ...), in order."""
    return [w.split("=", 1)[0] for w in words(text) if w.startswith("--") and len(w) > 2]


def outputs(text: str) -> list[str]:
    """The files and folders the line writes: the values of -o, --json PATH, --csv, ..."""
    ws = words(text)
    return [ws[i + 1] for i, w in enumerate(ws[:-1])
            if w in OUTPUT_OPTIONS and not ws[i + 1].startswith("-") and ws[i + 1] not in OPERATORS]


def uses(text: str, path: str) -> bool:
    """True when a word of the line is `path` (or KIND:`path`, or a file under it)."""
    return any(w == path or w.endswith(":" + path) or w.startswith(path.rstrip("/") + "/")
               for w in words(text))


def program(text: str) -> str:
    """The words that name the program: `scarab`, `.venv/bin/python -m lab.gap.withheld`."""
    ws = words(text)
    while ws and ASSIGNMENT.match(ws[0]):
        ws.pop(0)
    n = 3 if len(ws) >= 3 and ws[0].endswith("python") and ws[1] == "-m" else 1
    return " ".join(ws[:n])


def help_shell(line: DocLine) -> str:
    """The line's `--help` (make: `make -n TARGET`, what it would run)."""
    if is_compound(line.text):
        raise ValueError(f"{line.source}: a long command must stand alone on its line: {line.text}")
    command = strip_comment(line.text)
    if normalized(command).startswith("make "):
        return command.replace("make ", "make -n ", 1)
    return "\n".join([*line.prelude, f"{command} --help"])


def shell_text(line: DocLine) -> str:
    """The bash text that runs the line as written, after its block's assignments."""
    return "\n".join([*line.prelude, line.text])


def plan(lines: list[DocLine], run_slow: bool) -> list[Step]:
    """What one test run does with each line, in order. SLOW lines run as written only with
    run_slow; a line that uses a file a deferred line writes is deferred with it."""
    steps, unmade = [], {}  # file a deferred line would write -> that line's source
    for line in lines:
        rule = classify(line)
        needs = next((path for path in unmade if uses(line.text, path)), None)
        if rule.kind is Kind.SKIP:
            step = Step(line, rule.kind, How.SKIPPED, rule.why, None)
        elif rule.kind is Kind.LONG:
            step = Step(line, rule.kind, How.HELP, rule.why, help_shell(line))
        elif rule.kind is Kind.SLOW and not run_slow:
            step = Step(line, rule.kind, How.HELP, f"{rule.why}; as written in the slow test", help_shell(line))
        elif needs:
            step = Step(line, rule.kind, How.HELP, f"needs {needs}, made by {unmade[needs]} (not run here)",
                        help_shell(line))
        else:
            step = Step(line, rule.kind, How.AS_WRITTEN, rule.why, shell_text(line))
        if step.how is not How.AS_WRITTEN:
            unmade.update({path: line.source for path in outputs(line.text)})
        steps.append(step)
    return steps


def report(steps: list[Step], failed: dict[str, str]) -> str:
    """The visible list: per line what was done with it and why, and FAILED where it failed
    (`failed`: source -> the reason)."""
    counts = ", ".join(f"{sum(s.how is h for s in steps)} {h.value}" for h in How)
    rows = [f"{counts}; {len(failed)} failed"]
    for s in steps:
        note = "" if s.how is How.AS_WRITTEN else f"  [{s.why}]"
        mark = "FAILED " if s.line.source in failed else ""
        rows.append(f"{mark}{s.how.value:<15} {s.line.source:<28} {s.line.text}{note}")
    return "\n".join(rows)


# --- pointers: a reader has only the repository --------------------------------------------
OUTSIDE_POINTERS = re.compile(
    r"\.\./shared|\bshared/(?:realdata|seed|reference)|\bDESIGN(?:\.md| ?§| \d| section)|\b[Ii]ssue \d+")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def pointers_outside(markdown: str) -> list[str]:
    """Pointers a reader of the repository cannot follow: the shared folder, the design page
    and the issues of the engineers' tracker."""
    return [m.group(0) for m in OUTSIDE_POINTERS.finditer(markdown)]


def relative_links(markdown: str) -> list[tuple[str, str]]:
    """(path, anchor) of every markdown link into the repository ('' for a missing part)."""
    out = []
    for target in LINK.findall(markdown):
        if re.match(r"^[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        out.append((path, anchor))
    return out


def anchors(markdown: str) -> set[str]:
    """The anchors GitHub gives the headings: lower case, punctuation dropped, spaces to -."""
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*$", markdown, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        out.add(slug)
    return out
