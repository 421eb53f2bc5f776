"""Every command the user docs show runs as a newcomer would run it, and the docs point only
inside the repository.

For README.md, systemd/README.md and each docs/*.md, the lines of its ```sh blocks run top to
bottom in a scratch folder that looks like a checkout: `.venv/bin/` is the project's venv, `lab/`
and `systemd/` are the repository's, `~` is a scratch home. Cheap lines run as written; scarabctl
lines run as written against a `scarabd --hal mock` (restarted after a `shutdown`); long ones run
`--help`, which must exit 0 and name every option the line uses; install steps for the robot are
skipped with the reason. Which is which: tests/docs_commands.py (`RULES`). Each test prints the
list of what it did and why (`pytest -s` or `-rP`; also a `docs_commands` property in junit XML).
The slow variant also runs as written the lines of tens of seconds (training oe, `scarab gap`).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from docs_commands import (DocLine, How, Kind, Step, anchors, doc_lines, options, outputs, plan,
                           pointers_outside, program, relative_links, report)

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.executable).parent.parent  # the venv running the tests: `.venv` in the docs
USER_DOCS = sorted([REPO / "README.md", REPO / "systemd" / "README.md", *(REPO / "docs").glob("*.md")])
REPO_INPUTS = ("lab", "systemd")  # repository folders the documented commands read from
BAM_FIXTURE = REPO / "tests" / "data" / "gap" / "xl330-torque-on.json"
BAM_CLONE = re.compile(r"git clone https://github\.com/Rhoban/bam(?:\.git)? (\S+)")
RUN_TIMEOUT_S = 300
HELP_TIMEOUT_S = 60


def _name(doc: Path) -> str:
    return str(doc.relative_to(REPO))


def _lines(doc: Path) -> list[DocLine]:
    return doc_lines(doc.read_text(), _name(doc))


DOCS_WITH_COMMANDS = [d for d in USER_DOCS if _lines(d)]
DOCS_WITH_SLOW_COMMANDS = [d for d in DOCS_WITH_COMMANDS
                           if any(s.kind is Kind.SLOW for s in plan(_lines(d), run_slow=True))]


class Scratch:
    """A folder laid out like a checkout, and the environment a newcomer's shell would have."""

    def __init__(self, root: Path):
        self.root = root
        self.home = root / "home"
        for d in (self.home, root / "run", root / "docs" / "figures"):
            d.mkdir(parents=True)
        (root / ".venv").symlink_to(VENV)
        for name in REPO_INPUTS:
            (root / name).symlink_to(REPO / name)
        self.env = {k: v for k, v in os.environ.items()
                    if not k.startswith(("SCARABD_", "RUNTIME_DIRECTORY", "PYTEST_"))}
        self.env.update(HOME=str(self.home), XDG_RUNTIME_DIR=str(root / "run"), MPLBACKEND="Agg",
                        SCARAB_CACHE=str(root / "cache"), PATH=f"{VENV / 'bin'}:{os.environ['PATH']}")

    def bash(self, text: str, timeout: float) -> subprocess.CompletedProcess:
        cwd = REPO if text.startswith("make -n ") else self.root  # make -n: the repo's Makefile, dry
        try:
            return subprocess.run(["bash", "-e", "-o", "pipefail", "-c", text], cwd=cwd, env=self.env,
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            return subprocess.CompletedProcess(exc.cmd, -1, exc.stdout or "", f"timed out after {timeout} s")


def write_bam_stand_in(folder: Path) -> None:
    """The 16 BAM XL-330 runs where a clone of Rhoban/bam would have them, from the torque-on
    samples kept in tests/data (the test downloads nothing)."""
    target = folder / "bam" / "data.bak" / "processed"
    target.mkdir(parents=True)
    for run in json.loads(BAM_FIXTURE.read_text())["runs"]:
        goal, pos = run["goal_position_1e-4rad"], run["position_1e-4rad"]
        entries = [{"timestamp": i * run["dt"], "goal_position": g * 1e-4, "position": p * 1e-4,
                    "torque_enable": True} for i, (g, p) in enumerate(zip(goal, pos))]
        head = {k: run[k] for k in ("mass", "length", "kp", "vin", "motor", "trajectory", "dt")}
        (target / run["file"]).write_text(json.dumps({**head, "entries": entries}))


class MockDaemon:
    """scarabd --hal mock for the docs' scarabctl lines, started when the first one comes and
    again after a line shut it down; the lines find it through SCARABD_COMMAND/_TELEMETRY."""

    def __init__(self, start_daemon, scratch: Scratch):
        self.start_daemon, self.scratch, self.process = start_daemon, scratch, None

    def ensure_running(self) -> None:
        if self.process is None or self.process.proc.poll() is not None:
            self.process = self.start_daemon(hal="mock")
            self.scratch.env.update(SCARABD_COMMAND=self.process.command, SCARABD_TELEMETRY=self.process.telemetry)

    def settle_after(self, line: DocLine) -> None:
        if re.search(r"\bshutdown\b", line.text) and self.process is not None:
            self.process.proc.wait(30)  # sits down first; the next line needs a new daemon


def run_step(step: Step, scratch: Scratch, daemon: MockDaemon) -> str | None:
    """Runs one planned line; returns why it failed, or None."""
    if step.how is How.SKIPPED:
        if m := BAM_CLONE.search(step.line.text):
            write_bam_stand_in(scratch.root / m.group(1))
        return None
    if step.how is How.HELP:
        done = scratch.bash(step.shell, HELP_TIMEOUT_S)
        if done.returncode != 0:
            return f"--help exited {done.returncode}: {done.stderr.strip()[-600:]}"
        text = done.stdout
        missing = [o for o in options(step.line.text) if o not in text]
        if missing and not step.shell.startswith("make -n "):  # global options: the program's own help
            text += scratch.bash(f"{program(step.line.text)} --help", HELP_TIMEOUT_S).stdout
            missing = [o for o in missing if o not in text]
        return f"its --help does not name {', '.join(missing)}" if missing else None
    if step.kind is Kind.DAEMON:
        daemon.ensure_running()
    done = scratch.bash(step.shell, RUN_TIMEOUT_S)
    if step.kind is Kind.DAEMON:
        daemon.settle_after(step.line)
    if done.returncode != 0:
        return f"exited {done.returncode}: {(done.stderr.strip() or done.stdout.strip())[-600:]}"
    unwritten = [p for p in outputs(step.line.text) if not (scratch.root / os.path.expanduser(p)).exists()]
    return f"exit 0 but did not write {', '.join(unwritten)}" if unwritten else None


def run_doc(doc: Path, run_slow: bool, tmp_path: Path, start_daemon, record_property) -> None:
    scratch = Scratch(tmp_path / "checkout")
    daemon = MockDaemon(start_daemon, scratch)
    steps = plan(_lines(doc), run_slow=run_slow)
    failed = {}
    for step in steps:
        why = run_step(step, scratch, daemon)
        if why:
            failed[step.line.source] = why
    listing = report(steps, failed)
    print(f"\n{_name(doc)}: {listing}")
    record_property("docs_commands", listing)
    assert not failed, "\n".join(f"{src}: {why}" for src, why in failed.items()) + "\n\n" + listing


# The long lines (training oe, scarab gap, a walk: 1-3 min per doc) run as written only when
# asked, SCARAB_DOCS_SLOW=1; CI checks their --help, as the other tests cover what they do.
RUN_SLOW = os.environ.get("SCARAB_DOCS_SLOW") == "1"


@pytest.mark.parametrize("doc", DOCS_WITH_SLOW_COMMANDS if RUN_SLOW else DOCS_WITH_COMMANDS, ids=_name)
def test_documented_commands_run_as_written(doc, tmp_path, start_daemon, record_property):
    run_doc(doc, run_slow=RUN_SLOW, tmp_path=tmp_path, start_daemon=start_daemon, record_property=record_property)


@pytest.mark.parametrize("doc", USER_DOCS, ids=_name)
def test_docs_point_only_inside_the_repository(doc):
    text = doc.read_text()
    assert not pointers_outside(text), f"{_name(doc)} points outside the repository: {pointers_outside(text)}"
    broken = []
    for path, anchor in relative_links(text):
        target = (doc.parent / path).resolve() if path else doc
        if not target.exists():
            broken.append(f"{path}: no such file")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target.read_text()):
            broken.append(f"{path}#{anchor}: no such heading")
    assert not broken, f"{_name(doc)}: broken links: {broken}"


SAMPLE = """\
Text.

```sh
# a comment line
D=data/runs                                   # carried to the lines below
.venv/bin/scarab train log.csv --kind oe \\
    -o lf.oe                                  # slow
.venv/bin/scarabctl estimator load lf.oe --leg RF
sudo systemctl enable --now scarabd
.venv/bin/scarab log import bam $(ls $D/*.json | head -2) -o bench.csv
```

```toml
[not] = "a command"
```
"""


def test_the_sample_block_gives_four_lines_continuations_joined_and_the_assignment_carried():
    lines = doc_lines(SAMPLE, "S.md")
    assert [ln.source for ln in lines] == ["S.md:6", "S.md:8", "S.md:9", "S.md:10"]
    assert lines[0].text.startswith(".venv/bin/scarab train log.csv --kind oe -o lf.oe")
    assert all(ln.prelude == ("D=data/runs",) for ln in lines)
    assert outputs(lines[3].text) == ["bench.csv"]


def test_a_line_that_needs_the_file_of_a_deferred_line_is_deferred_with_it():
    fast = plan(doc_lines(SAMPLE, "S.md"), run_slow=False)
    assert [s.how for s in fast] == [How.HELP, How.HELP, How.SKIPPED, How.AS_WRITTEN]
    assert "lf.oe" in fast[1].why and fast[1].shell.endswith("--leg RF --help")
    slow = plan(doc_lines(SAMPLE, "S.md"), run_slow=True)
    assert [s.how for s in slow] == [How.AS_WRITTEN, How.AS_WRITTEN, How.SKIPPED, How.AS_WRITTEN]


def test_a_long_command_chained_with_another_on_one_line_is_refused():
    with pytest.raises(ValueError, match="stand alone"):
        plan(doc_lines("```sh\n.venv/bin/scarab walk --distance 1 | tee walk.txt\n```\n", "S.md"), run_slow=False)
