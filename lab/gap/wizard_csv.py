"""Read ROBOTIS Dynamixel Wizard graph exports (CSV) of a position step into `scarab-log v1`.

    scarab log import wizard FILE.csv [FILE.csv ...] -o OUT.csv [--goal TICKS] [--period S] [--before S] [--after S]

A Wizard export: five header lines (`DYNAMIXEL Graph,2` / `<model>,<model number>` /
`ItemCount,1` / `<item>,<colour>,...` / `Time[ms],<item>`), then rows `time_ms,value`. Only
one graphed item, Present Position (ticks), is read. The exports' quirks, each handled and
counted, never silently:

* rows broken across two lines (a line `8`, or `,499`): a row without exactly two integer
  fields is dropped (`broken`);
* a bogus timestamp (a small time after seconds of recording): a row whose time does not
  increase over the last kept row is dropped (`backwards`);
* a position outside 0..1023 is dropped (`out_of_range`);
* irregular sampling (~60 Hz, host timestamps): resampled onto a fixed `period` by linear
  interpolation, as the BAM importer does with raw runs;
* the goal is not logged: the step is found from the motion (lab.gap.step_response) and the
  goal estimated as the settled value plus the compliance error (`estimate_goal`), unless given.

The log: one joint `arm` (`set_arm`, `meas_arm`, rad, 0 = tick 512 as in hal.ax12); `set_arm`
holds the rest value until the motion start and the goal after it (the command itself was a few
ms earlier: the emulated servo's reading leaves 4-5 ms after its goal changes, less than the
recording's sample interval). Several files go into one log one after another, separated by a
1 s hole (separate replay segments). The header counts what was dropped and says where each
run's goal came from. Design: docs/design/ax12-calibration.md ("The data").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from hal.ax12 import CENTER_TICK, MAX_TICK, RAD_PER_TICK
from lab.gap.step_response import StepResponse, StepResponseError, measure_step
from lab.logio import JointLog, write_log

JOINT = "arm"
RUN_GAP_S = 1.0  # hole between concatenated runs (as lab.gap.bam)
DEFAULT_PERIOD = 0.005  # s
FACTORY_MARGIN = 1  # ticks, the AX-12A's factory compliance margin (control table 26/27)
HEADER_LINES = 5
MAGIC = "DYNAMIXEL Graph"
ITEM = "Present Position"
REASONS = ("broken", "backwards", "out_of_range")


class WizardFormatError(ValueError):
    """A file that is not a usable Wizard export; str() names the file and the problem."""


@dataclass(frozen=True)
class DroppedRow:
    line: int  # 1-based line number in the file
    text: str
    reason: str  # one of REASONS


@dataclass(frozen=True)
class WizardRecording:
    """One Wizard export: the kept rows (time increasing) and the dropped ones."""

    path: str
    model: str  # e.g. "AX-12A"
    model_number: int
    t: np.ndarray  # (N,) s, strictly increasing, from the file's time origin
    ticks: np.ndarray  # (N,) int, Present Position
    rows_read: int  # data lines (non-blank) after the header
    dropped: tuple[DroppedRow, ...]

    def dropped_count(self, reason: str) -> int:
        return sum(1 for d in self.dropped if d.reason == reason)

    def step(self) -> StepResponse:
        """The step response of the reading (ticks); WizardFormatError if there is none."""
        try:
            return measure_step(self.t, self.ticks)
        except StepResponseError as exc:
            raise WizardFormatError(f"{self.path}: no position step to import: {exc}") from None


def _int_field(text: str) -> int | None:
    s = text.strip()
    if not s or not (s.isdigit() or (s[0] in "+-" and s[1:].isdigit())):
        return None
    return int(s)


def parse_wizard_csv(lines: Sequence[str], where: str) -> WizardRecording:
    """Parse the lines of a Wizard export (see the module docstring)."""
    lines = [ln.rstrip("\r\n") for ln in lines]
    if not lines or not any(ln.strip() for ln in lines):
        raise WizardFormatError(f"{where}: empty file")
    head = [ln.split(",") for ln in lines[:HEADER_LINES]]
    if head[0][0].strip() != MAGIC:
        raise WizardFormatError(f"{where}:1: not a Dynamixel Wizard graph export "
                                f"(the first line must start with '{MAGIC},', got {lines[0][:40]!r})")
    if len(lines) < HEADER_LINES:
        raise WizardFormatError(f"{where}: the header ends after {len(lines)} line(s); a Wizard export has {HEADER_LINES}")
    model = head[1][0].strip()
    number = _int_field(head[1][1]) if len(head[1]) > 1 else None
    if not model or number is None:
        raise WizardFormatError(f"{where}:2: expected '<model>,<model number>', got {lines[1]!r}")
    if head[2][0].strip() != "ItemCount" or len(head[2]) < 2 or _int_field(head[2][1]) is None:
        raise WizardFormatError(f"{where}:3: expected 'ItemCount,<n>', got {lines[2]!r}")
    count = _int_field(head[2][1])
    if count != 1:
        raise WizardFormatError(f"{where}:3: {count} graphed items; this reader takes exports of one item ({ITEM})")
    if head[3][0].strip() != ITEM:
        raise WizardFormatError(f"{where}:4: the graphed item is {head[3][0].strip()!r}; this reader takes {ITEM!r}")
    columns = [c.strip() for c in head[4]]
    if columns != ["Time[ms]", ITEM]:
        raise WizardFormatError(f"{where}:5: expected columns 'Time[ms],{ITEM}', got {lines[4]!r}")

    t, x, dropped, read = [], [], [], 0
    for number_, raw in enumerate(lines[HEADER_LINES:], HEADER_LINES + 1):
        if not raw.strip():
            continue
        read += 1
        fields = raw.split(",")
        values = [_int_field(f) for f in fields] if len(fields) == 2 else [None]
        if any(v is None for v in values):
            dropped.append(DroppedRow(number_, raw, "broken"))
            continue
        ms, pos = values
        if t and ms <= t[-1]:
            dropped.append(DroppedRow(number_, raw, "backwards"))
            continue
        if not 0 <= pos <= MAX_TICK:
            dropped.append(DroppedRow(number_, raw, "out_of_range"))
            continue
        t.append(ms)
        x.append(pos)
    if len(t) < 2:
        raise WizardFormatError(f"{where}: {len(t)} usable row(s) of {read}; nothing to import")
    if len(dropped) > len(t):
        raise WizardFormatError(f"{where}: {len(dropped)} of {read} rows are broken or out of order; "
                                "this does not look like a Wizard export")
    return WizardRecording(where, model, int(number), np.array(t, dtype=float) / 1000.0, np.array(x, dtype=np.int64),
                           read, tuple(dropped))


def read_wizard_csv(path: str | Path) -> WizardRecording:
    where = str(path)
    try:
        with open(path, encoding="utf-8-sig") as f:
            lines = f.read().splitlines()
    except OSError as exc:
        raise WizardFormatError(f"{where}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise WizardFormatError(f"{where}: not a text file ({exc.reason})") from None
    return parse_wizard_csv(lines, where)


@dataclass(frozen=True)
class GoalEstimate:
    goal: int  # ticks
    settled: float
    approach: int  # +1: the servo came to rest moving up (toward higher ticks), -1 down
    source: str  # "estimated" or "given"


def estimate_goal(t: np.ndarray, ticks: np.ndarray, response: StepResponse, margin: int = FACTORY_MARGIN) -> GoalEstimate:
    """The goal the recording does not log: the settled value plus the compliance error.

    The AX-12's compliance curve gives no drive within `margin` ticks of the goal, so a servo
    comes to rest at most `margin` short of its goal, on the side it last approached from: a
    trace that undershoots the settled value after its peak (or never overshoots) came to rest
    moving toward the step's end, goal = settled + margin in the step's direction; one that
    only overshoots came back from beyond, goal = settled - margin. Uncertain to +-margin, as
    the reading flickers by a tick at rest."""
    sign = 1 if response.step > 0 else -1
    after = (t >= response.motion_start + response.peak_time) & (t < response.motion_start + 1.0)
    rel = sign * (ticks[after] - response.settled)
    band = max(response.rest_band, 0.0)
    overshoots = sign * (response.peak - response.settled) > band
    undershoots = rel.size > 0 and rel.min() < -band
    approach = sign if (undershoots or not overshoots) else -sign
    return GoalEstimate(int(round(response.settled + approach * margin)), response.settled, approach, "estimated")


@dataclass(frozen=True)
class ImportedRun:
    recording: WizardRecording
    response: StepResponse
    goal: GoalEstimate
    start: float  # s, time of the run's first row in the log
    step_at: float  # s, time in the log where set_arm steps (the run's motion start)


def ticks_to_rad(ticks) -> np.ndarray:
    return (np.asarray(ticks, dtype=float) - CENTER_TICK) * RAD_PER_TICK


def recordings_to_log(recordings: Sequence[WizardRecording], period: float = DEFAULT_PERIOD,
                      goal: int | None = None, before: float | None = None, after: float | None = None,
                      margin: int = FACTORY_MARGIN) -> tuple[JointLog, list[ImportedRun]]:
    """One scarab-log v1 of the recordings, one after another; and what was found in each.
    `goal` (ticks) overrides the estimate for every run; `before` / `after` keep only that many
    seconds before / after each run's motion start (so each run fills whole replay segments)."""
    if not recordings:
        raise WizardFormatError("no Wizard files given")
    if not (math.isfinite(period) and 0 < period <= 0.1):
        raise ValueError(f"period must be in (0, 0.1] s, got {period}")
    models = {r.model for r in recordings}
    if len(models) > 1:
        raise WizardFormatError(f"the files record different servo models ({', '.join(sorted(models))}); "
                                "one log describes one bench")
    ts, sets, meas, runs = [], [], [], []
    start = 0.0
    for rec in recordings:
        resp = rec.step()
        if goal is not None:
            if not 0 <= goal <= MAX_TICK:
                raise ValueError(f"goal must be in 0..{MAX_TICK} ticks, got {goal}")
            g = GoalEstimate(int(goal), resp.settled, 1 if goal >= resp.settled else -1, "given")
        else:
            g = estimate_goal(rec.t, rec.ticks, resp, margin)
        t0 = rec.t[0] if before is None else max(rec.t[0], resp.motion_start - before)
        t1 = rec.t[-1] if after is None else min(rec.t[-1], resp.motion_start + after)
        grid = t0 + np.arange(int(math.floor((t1 - t0) / period + 1e-9)) + 1) * period
        if len(grid) < 2:
            raise WizardFormatError(f"{rec.path}: shorter than two periods of {period:g} s")
        x = np.interp(grid, rec.t, rec.ticks.astype(float))
        s = np.where(grid < resp.motion_start, resp.initial, float(g.goal))
        runs.append(ImportedRun(rec, resp, g, start, start + resp.motion_start - grid[0]))
        ts.append(start + grid - grid[0])
        sets.append(ticks_to_rad(s))
        meas.append(ticks_to_rad(x))
        start = float(ts[-1][-1] + RUN_GAP_S)
    dropped = {reason: sum(r.dropped_count(reason) for r in recordings) for reason in REASONS}
    meta = {
        "period": f"{period:g}",
        "source": "Dynamixel Wizard " + " ".join(Path(r.path).name for r in recordings),
        "servo": recordings[0].model,
        "runs": str(len(recordings)),
        "goal_ticks": ";".join(str(r.goal.goal) for r in runs),
        "goal_from": "given" if goal is not None else f"estimated_settled_plus_margin_{margin}",
        "step_at": ";".join(f"{r.step_at:.4f}" for r in runs),
        "rows_read": str(sum(r.rows_read for r in recordings)),
        **{f"{reason}_rows_dropped": str(n) for reason, n in dropped.items()},
    }
    log = JointLog(meta=meta, t=np.concatenate(ts), leg=None, joints=(JOINT,),
                   set=np.concatenate(sets)[:, None], meas=np.concatenate(meas)[:, None])
    return log, runs


def _dropped_summary(recordings: Sequence[WizardRecording]) -> str:
    parts = []
    for reason in REASONS:
        rows = [(Path(r.path).name, d.line) for r in recordings for d in r.dropped if d.reason == reason]
        if rows:
            where = ", ".join(f"{name}:{line}" for name, line in rows[:6]) + (", ..." if len(rows) > 6 else "")
            parts.append(f"{len(rows)} {reason.replace('_', ' ')} ({where})")
    return "; ".join(parts) if parts else "none"


def import_recordings(paths: Sequence[str | Path], output: str | Path, period: float | None = None,
                      goal: int | None = None, before: float | None = None, after: float | None = None) -> str:
    """Check the arguments, write `paths` into `output`; returns the summary (one line per run
    and the dropped rows). Raises UserError (bad options, unwritable output) or
    WizardFormatError (a bad file); no file is left behind."""
    from scarabd.cliutil import UserError, check_output_path

    period = DEFAULT_PERIOD if period is None else period
    if not (math.isfinite(period) and 0 < period <= 0.1):
        raise UserError(f"--period must be in (0, 0.1] s, got {period}")
    if goal is not None and not 0 <= goal <= MAX_TICK:
        raise UserError(f"--goal must be in 0..{MAX_TICK} ticks, got {goal}")
    for option, value in (("--before", before), ("--after", after)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise UserError(f"{option} must be >= 0 s, got {value}")
    check_output_path(output)
    recordings = [read_wizard_csv(p) for p in paths]
    log, runs = recordings_to_log(recordings, period, goal, before, after)
    write_log(output, log)
    lines = [f"wrote {output}: {len(log)} samples of {len(runs)} run(s) at {period:g} s"]
    for r in runs:
        s = r.response
        lines.append(f"  {Path(r.recording.path).name}: {len(r.recording.t)} of {r.recording.rows_read} rows, "
                     f"step {s.initial:g} -> {s.settled:g} ticks at t={s.motion_start:.3f} s, goal {r.goal.goal} "
                     f"({r.goal.source}), overshoot {s.overshoot_pct:.1f} %, peak {1000 * s.peak_time:.0f} ms")
    lines.append(f"  dropped rows: {_dropped_summary(recordings)}")
    return "\n".join(lines)
