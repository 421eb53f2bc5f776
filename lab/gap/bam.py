"""Convert Rhoban BAM pendulum-bench runs (JSON) to `scarab-log v1`, the input of `scarab gap`.

    python -m lab.gap.bam RUN.json [RUN.json ...] -o OUT.csv [--period 0.005]

One joint, `arm` (columns `set_arm,meas_arm`, no `leg`): set = `goal_position`, meas =
`position`, both rad. Processed runs (top-level `dt`) keep their fixed step; raw runs (irregular
timestamps) are resampled onto `--period` by linear interpolation.

Torque-off samples (`torque_enable == false`: the servo is de-energised and the arm falls freely)
are *dropped*, because no position-loop plant can replay them. Dropping leaves a hole in `t`, and
scarab-log readers split segments at any step longer than 1.5 periods, so no replay ever spans
the hole; the header counts what was dropped (`torque_off_dropped=N`).

Several runs go into one log one after another, separated by a 1 s hole (so they are separate
segments). The header keeps the bench description (`mass`, `length`, `vin`, `motor`), `kp` when
all runs share it (else `kp=mixed`), and always `kp_by_time=T0:KP;T1:KP;...`: the start time of
each run and its P-gain register, so a plant can give each segment its own gain. `trajectory`
lists the runs' trajectory names joined by `+`.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from lab.logio import JointLog, write_log

JOINT = "arm"
RUN_GAP_S = 1.0  # hole between concatenated runs, far beyond the 1.5-period segment split
BENCH_KEYS = ("mass", "length", "vin", "motor")  # must agree between runs put in one log
_ENTRY_KEYS = ("timestamp", "goal_position", "position", "torque_enable")


class BamFormatError(ValueError):
    """A BAM file that cannot be converted; str() names the file and the problem."""


@dataclass(frozen=True)
class BamRun:
    path: str
    meta: dict  # top-level keys except `entries`
    t: np.ndarray  # (N,) s, increasing
    goal: np.ndarray  # (N,) rad
    position: np.ndarray  # (N,) rad
    torque_on: np.ndarray  # (N,) bool

    @property
    def kp(self) -> float:
        return float(self.meta["kp"])


def _finite_number(value, what: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BamFormatError(f"{where}: {what} must be a finite number, got {value!r}")
    return float(value)


def parse_bam_run(data, where: str) -> BamRun:
    """Validate one decoded BAM JSON document."""
    if not isinstance(data, dict):
        raise BamFormatError(f"{where}: not a BAM run (the top level must be a JSON object)")
    for key in ("kp", "entries", *BENCH_KEYS[:2]):
        if key not in data:
            raise BamFormatError(f"{where}: missing top-level key {key!r}")
    kp = _finite_number(data["kp"], "kp", where)
    if kp <= 0:
        raise BamFormatError(f"{where}: kp must be positive, got {kp!r}")
    for key in ("mass", "length"):
        if _finite_number(data[key], key, where) <= 0:
            raise BamFormatError(f"{where}: {key} must be positive, got {data[key]!r}")
    entries = data["entries"]
    if not isinstance(entries, list) or len(entries) < 2:
        raise BamFormatError(f"{where}: 'entries' must be a list of at least 2 samples")
    cols = {k: [] for k in _ENTRY_KEYS}
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise BamFormatError(f"{where}: entries[{i}] is not an object")
        for k in _ENTRY_KEYS:
            if k not in e:
                raise BamFormatError(f"{where}: entries[{i}] lacks {k!r}")
        if not isinstance(e["torque_enable"], bool):
            raise BamFormatError(f"{where}: entries[{i}].torque_enable must be true or false")
        cols["torque_enable"].append(e["torque_enable"])
        for k in _ENTRY_KEYS[:3]:
            cols[k].append(_finite_number(e[k], f"entries[{i}].{k}", where))
    t = np.array(cols["timestamp"])
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise BamFormatError(f"{where}: entries[{i}].timestamp {t[i]!r} does not increase")
    meta = {k: v for k, v in data.items() if k != "entries"}
    return BamRun(where, meta, t, np.array(cols["goal_position"]), np.array(cols["position"]),
                  np.array(cols["torque_enable"], dtype=bool))


def read_bam_run(path: str | Path) -> BamRun:
    where = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as exc:
        raise BamFormatError(f"{where}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise BamFormatError(f"{where}: not a text file ({exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise BamFormatError(f"{where}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    return parse_bam_run(data, where)


def _on_grid(run: BamRun, period: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(t, goal, position, torque_on) on a fixed step, and that step."""
    dt = run.meta.get("dt")
    if dt is not None and period is None:
        dt = _finite_number(dt, "dt", run.path)
        steps = np.diff(run.t)
        if dt <= 0 or np.abs(steps - dt).max() > 0.01 * dt:
            raise BamFormatError(f"{run.path}: timestamps are not on the declared dt={dt!r} grid")
        return run.t - run.t[0], run.goal, run.position, run.torque_on, dt
    step = period if period is not None else 0.005
    grid = np.arange(run.t[0], run.t[-1] + 1e-12, step)
    if len(grid) < 2:
        raise BamFormatError(f"{run.path}: shorter than two periods of {step} s")
    # A resampled sample is torque-on only if both raw neighbours are.
    idx = np.clip(np.searchsorted(run.t, grid, side="right"), 1, len(run.t) - 1)
    on = run.torque_on[idx - 1] & run.torque_on[idx]
    on[grid == run.t[0]] = run.torque_on[0]
    return (grid - grid[0], np.interp(grid, run.t, run.goal), np.interp(grid, run.t, run.position),
            on, step)


def runs_to_log(runs: Sequence[BamRun], period: float | None = None) -> JointLog:
    """One scarab-log v1 with every run's torque-on samples, runs separated by a hole."""
    if not runs:
        raise BamFormatError("no BAM runs given")
    first = runs[0]
    for run in runs[1:]:
        for key in BENCH_KEYS:
            if run.meta.get(key) != first.meta.get(key):
                raise BamFormatError(
                    f"{run.path}: {key}={run.meta.get(key)!r} differs from {first.path} "
                    f"({first.meta.get(key)!r}); one log describes one bench")
    ts, sets, meas, kp_marks = [], [], [], []
    dropped, start, step = 0, 0.0, None
    for run in runs:
        t, goal, pos, on, dt = _on_grid(run, period)
        if step is None:
            step = dt
        elif abs(dt - step) > 1e-9:
            raise BamFormatError(f"{run.path}: step {dt} s differs from the first run's {step} s; "
                                 "give --period to resample all runs")
        if not on.any():
            raise BamFormatError(f"{run.path}: no torque-on samples (the servo was never driven)")
        dropped += int((~on).sum())
        kp_marks.append(f"{start:g}:{run.kp:g}")
        ts.append(start + t[on])
        sets.append(goal[on])
        meas.append(pos[on])
        start = float(start + t[-1] + RUN_GAP_S)
    kps = sorted({run.kp for run in runs})
    meta = {
        "period": f"{step:g}",
        "source": "Rhoban/bam pendulum bench " + " ".join(Path(r.path).name for r in runs),
        **{k: str(first.meta[k]) for k in BENCH_KEYS if k in first.meta},
        "kp": f"{kps[0]:g}" if len(kps) == 1 else "mixed",
        "kp_by_time": ";".join(kp_marks),
        "trajectory": "+".join(str(r.meta.get("trajectory", "unknown")) for r in runs),
        "torque_off_dropped": str(dropped),
    }
    return JointLog(meta=meta, t=np.concatenate(ts), leg=None, joints=(JOINT,),
                    set=np.concatenate(sets)[:, None], meas=np.concatenate(meas)[:, None])


def parse_kp_by_time(text: str) -> list[tuple[float, float]]:
    """`T0:KP;T1:KP` -> [(t0, kp), ...] sorted by time; ValueError if malformed."""
    marks = []
    for part in text.split(";"):
        t, sep, kp = part.partition(":")
        if not sep:
            raise ValueError(f"kp_by_time entry {part!r} is not T:KP")
        marks.append((float(t), float(kp)))
    return sorted(marks)


def convert(paths: Sequence[str | Path], out: str | Path, period: float | None = None) -> JointLog:
    log = runs_to_log([read_bam_run(p) for p in paths], period)
    write_log(out, log)
    return log


def import_runs(runs: Sequence[str | Path], output: str | Path, period: float | None = None) -> str:
    """Check the arguments, write `runs` into `output`; returns the one-line summary. Raises
    UserError (a bad period, an unwritable output) or BamFormatError (a bad run), no file left."""
    from scarabd.cliutil import UserError, check_output_path

    if period is not None and not (math.isfinite(period) and 0 < period <= 0.1):
        raise UserError(f"--period must be in (0, 0.1] s, got {period}")
    check_output_path(output)
    log = convert(runs, output, period)
    return (f"wrote {output}: {len(log)} samples of {len(runs)} run(s), "
            f"{log.meta['torque_off_dropped']} torque-off samples dropped")


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m lab.gap.bam`; users have `scarab log import bam` (lab.cli.log), the same job."""
    from scarabd.cliutil import UserError

    ap = argparse.ArgumentParser(prog="python -m lab.gap.bam",
                                 description="Convert Rhoban BAM pendulum runs (JSON) to one scarab-log v1 CSV.")
    ap.add_argument("runs", nargs="+", help="BAM run files (.json)")
    ap.add_argument("-o", "--output", required=True, help="scarab-log v1 CSV to write")
    ap.add_argument("--period", type=float, default=None,
                    help="resample every run onto this step (s); default: the runs' own dt, 0.005 for raw runs")
    args = ap.parse_args(argv)
    try:
        print(import_runs(args.runs, args.output, args.period))
    except (UserError, BamFormatError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
