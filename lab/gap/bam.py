"""Convert BAM pendulum-bench runs (JSON: Rhoban's XL-330, the qua-robotics fork's STS3032) to
`scarab-log v1`, the input of `scarab gap`.

    python -m lab.gap.bam RUN.json [RUN.json ...] -o OUT.csv [--period 0.005]

One joint, `arm` (columns `set_arm,meas_arm`, no `leg`): set = `goal_position`, meas =
`position`, both rad. Processed runs (top-level `dt`) keep their fixed step; raw runs (irregular
timestamps) are resampled onto `--period` by linear interpolation.

Torque-off samples (`torque_enable == false`: the servo is de-energised and the arm falls freely)
are *dropped*, because no position-loop plant can replay them. Dropping leaves a hole in `t`, and
scarab-log readers split segments at any step longer than 1.5 periods, so no replay ever spans
the hole; the header counts what was dropped (`torque_off_dropped=N`).

The recorders' quirks are handled and counted in the header (the Feetech STS3032 runs of the
qua-robotics fork, `shared/realdata/qua-sts3032-6v`, have all of them):

* `input_volts` in 0.1 V units (the STS recorder: median 58 = 5.8 V): a run whose `motor` is a
  Feetech `sts*` or whose median reading is above 20 is scaled by 0.1; the header gives the
  supply as read (`input_volts_median/min/max`, V) and the scale (`input_volts_unit=0.1V`);
* torque off (`lift_and_drop`: the STS disables torque at t ~ 2 s): dropped, above;
* irregular sampling (~150 Hz, 4-22 ms): resampled as raw runs are, the header says from what
  (`raw_dt_median`, `raw_dt_max`); a grid sample inside a raw gap longer than MAX_RAW_GAP_S is
  dropped (a hole, so no segment spans it; `raw_gap_samples_dropped=N`);
* position spikes (a reading one or two samples long far from both neighbours, the STS line's
  glitch): found on each torque-on stretch by lab.gap.outliers.spikes_1d and removed before
  resampling (processed runs: replaced by the line through their neighbours), so the grid never
  interpolates a spike into a real-looking reading (`position_spikes=N`).

`model_kp` (option `--model-kp`) writes that P-gain as every run's register, for a held-out
test in which the model is *not* told a gain change; the recorded registers stay in the header
as `kp_recorded_by_time=` (no plant reads it).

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

from lab.gap.outliers import spikes_1d
from lab.logio import JointLog, write_log

JOINT = "arm"
RUN_GAP_S = 1.0  # hole between concatenated runs, far beyond the 1.5-period segment split
BENCH_KEYS = ("mass", "length", "vin", "motor")  # must agree between runs put in one log
_ENTRY_KEYS = ("timestamp", "goal_position", "position", "torque_enable")
ENCODER_RESOLUTION = 2 * math.pi / 4096  # rad: the 12-bit encoders of BAM's servos (XL-330, STS3032)
MAX_RAW_GAP_S = 0.05  # a raw gap longer than this is not interpolated across
DECIVOLT_MEDIAN = 20.0  # a median input_volts above this is in 0.1 V units (no bench runs at 20 V)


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
    volts: np.ndarray | None = None  # (N,) V as read (input_volts, scaled to volts), if recorded
    volts_scale: float = 1.0  # the factor input_volts was read with (0.1: in 0.1 V units)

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
    volts, scale = None, 1.0
    if all("input_volts" in e for e in entries):
        raw = np.array([_finite_number(e["input_volts"], f"entries[{i}].input_volts", where)
                        for i, e in enumerate(entries)])
        scale = 0.1 if (str(meta.get("motor", "")).lower().startswith("sts")
                        or float(np.median(raw)) > DECIVOLT_MEDIAN) else 1.0
        volts = raw * scale
    return BamRun(where, meta, t, np.array(cols["goal_position"]), np.array(cols["position"]),
                  np.array(cols["torque_enable"], dtype=bool), volts, scale)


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


def run_spikes(run: BamRun) -> np.ndarray:
    """(N,) mask of the raw position spikes, each torque-on stretch searched on its own
    (lab.gap.outliers.spikes_1d: short excursions far from both neighbours, judged by the run's
    own motion; a free fall after torque-off is not searched)."""
    mask = np.zeros(len(run.t), dtype=bool)
    on = np.r_[False, run.torque_on, False]
    starts = np.flatnonzero(on[1:] & ~on[:-1])
    ends = np.flatnonzero(~on[1:] & on[:-1])
    for a, b in zip(starts, ends):
        mask[a:b] = spikes_1d(run.position[a:b], ENCODER_RESOLUTION)
    return mask


@dataclass(frozen=True)
class _Grid:
    t: np.ndarray
    goal: np.ndarray
    position: np.ndarray
    on: np.ndarray  # samples kept (torque on and not inside a raw gap)
    step: float
    torque_off: int  # grid samples dropped because the servo was off
    gap_dropped: int  # grid samples dropped inside a raw gap longer than MAX_RAW_GAP_S
    spikes: int  # raw position spikes removed
    raw_dt: tuple[float, float] | None  # (median, max) raw sample step, for resampled runs


def _on_grid(run: BamRun, period: float | None) -> _Grid:
    """The run on a fixed step, its spikes removed, and what was dropped."""
    spikes = run_spikes(run)
    dt = run.meta.get("dt")
    if dt is not None and period is None:
        dt = _finite_number(dt, "dt", run.path)
        steps = np.diff(run.t)
        if dt <= 0 or np.abs(steps - dt).max() > 0.01 * dt:
            raise BamFormatError(f"{run.path}: timestamps are not on the declared dt={dt!r} grid")
        pos = run.position
        if spikes.any() and not spikes.all():
            idx = np.arange(len(pos))
            pos = pos.copy()
            pos[spikes] = np.interp(idx[spikes], idx[~spikes], run.position[~spikes])
        return _Grid(run.t - run.t[0], run.goal, pos, run.torque_on, dt, int((~run.torque_on).sum()), 0,
                     int(spikes.sum()), None)
    step = period if period is not None else 0.005
    grid = np.arange(run.t[0], run.t[-1] + 1e-12, step)
    if len(grid) < 2:
        raise BamFormatError(f"{run.path}: shorter than two periods of {step} s")
    keep = ~spikes
    t_k, on_k = run.t[keep], run.torque_on[keep]
    if len(t_k) < 2:
        raise BamFormatError(f"{run.path}: fewer than two readings left after removing spikes")
    # A resampled sample is torque-on only if both raw neighbours are.
    idx = np.clip(np.searchsorted(t_k, grid, side="right"), 1, len(t_k) - 1)
    on = on_k[idx - 1] & on_k[idx]
    on[grid == t_k[0]] = on_k[0]
    torque_off = int((~on).sum())
    inside_gap = (t_k[idx] - t_k[idx - 1] > MAX_RAW_GAP_S) & on
    steps = np.diff(run.t)
    return _Grid(grid - grid[0], np.interp(grid, t_k, run.goal[keep]), np.interp(grid, t_k, run.position[keep]),
                 on & ~inside_gap, step, torque_off, int(inside_gap.sum()), int(spikes.sum()),
                 (float(np.median(steps)), float(steps.max())))


def runs_to_log(runs: Sequence[BamRun], period: float | None = None, model_kp: float | None = None) -> JointLog:
    """One scarab-log v1 with every run's torque-on samples, runs separated by a hole. With
    `model_kp`, every run's P-gain register is written as that value (the recorded ones are
    kept as `kp_recorded_by_time`)."""
    if not runs:
        raise BamFormatError("no BAM runs given")
    first = runs[0]
    for run in runs[1:]:
        for key in BENCH_KEYS:
            if run.meta.get(key) != first.meta.get(key):
                raise BamFormatError(
                    f"{run.path}: {key}={run.meta.get(key)!r} differs from {first.path} "
                    f"({first.meta.get(key)!r}); one log describes one bench")
    ts, sets, meas, kp_marks, recorded_marks = [], [], [], [], []
    dropped, gap_dropped, spikes, start, step = 0, 0, 0, 0.0, None
    raw_dts, volts, scales = [], [], set()
    for run in runs:
        g = _on_grid(run, period)
        if step is None:
            step = g.step
        elif abs(g.step - step) > 1e-9:
            raise BamFormatError(f"{run.path}: step {g.step} s differs from the first run's {step} s; "
                                 "give --period to resample all runs")
        if not g.on.any():
            raise BamFormatError(f"{run.path}: no torque-on samples (the servo was never driven)")
        dropped += g.torque_off
        gap_dropped += g.gap_dropped
        spikes += g.spikes
        if g.raw_dt is not None:
            raw_dts.append(g.raw_dt)
        if run.volts is not None:
            volts.append(run.volts[run.torque_on] if run.torque_on.any() else run.volts)
            scales.add(run.volts_scale)
        kp_marks.append(f"{start:g}:{(model_kp if model_kp is not None else run.kp):g}")
        recorded_marks.append(f"{start:g}:{run.kp:g}")
        ts.append(start + g.t[g.on])
        sets.append(g.goal[g.on])
        meas.append(g.position[g.on])
        start = float(start + g.t[-1] + RUN_GAP_S)
    kps = sorted({run.kp for run in runs}) if model_kp is None else [model_kp]
    meta = {
        "period": f"{step:g}",
        "source": f"BAM pendulum bench ({first.meta.get('motor', 'servo')}) " + " ".join(Path(r.path).name for r in runs),
        **{k: str(first.meta[k]) for k in BENCH_KEYS if k in first.meta},
        "kp": f"{kps[0]:g}" if len(kps) == 1 else "mixed",
        "kp_by_time": ";".join(kp_marks),
        "trajectory": "+".join(str(r.meta.get("trajectory", "unknown")) for r in runs),
        "torque_off_dropped": str(dropped),
        "position_spikes": str(spikes),
    }
    if model_kp is not None:
        meta["kp_recorded_by_time"] = ";".join(recorded_marks)
    if raw_dts:
        meta["raw_dt_median"] = f"{float(np.median([d[0] for d in raw_dts])):.4g}"
        meta["raw_dt_max"] = f"{max(d[1] for d in raw_dts):.4g}"
        meta["raw_gap_samples_dropped"] = str(gap_dropped)
    if volts:
        v = np.concatenate(volts)
        meta["input_volts_median"] = f"{float(np.median(v)):.3g}"
        meta["input_volts_min"] = f"{float(v.min()):.3g}"
        meta["input_volts_max"] = f"{float(v.max()):.3g}"
        meta["input_volts_unit"] = "+".join(f"{x:g}V" for x in sorted(scales))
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


def convert(paths: Sequence[str | Path], out: str | Path, period: float | None = None,
            model_kp: float | None = None) -> JointLog:
    log = runs_to_log([read_bam_run(p) for p in paths], period, model_kp)
    write_log(out, log)
    return log


def import_runs(runs: Sequence[str | Path], output: str | Path, period: float | None = None,
                model_kp: float | None = None) -> str:
    """Check the arguments, write `runs` into `output`; returns the one-line summary. Raises
    UserError (a bad period, an unwritable output) or BamFormatError (a bad run), no file left."""
    from scarabd.cliutil import UserError, check_output_path

    if period is not None and not (math.isfinite(period) and 0 < period <= 0.1):
        raise UserError(f"--period must be in (0, 0.1] s, got {period}")
    if model_kp is not None and not (math.isfinite(model_kp) and model_kp > 0):
        raise UserError(f"--model-kp must be a positive number, got {model_kp}")
    check_output_path(output)
    log = convert(runs, output, period, model_kp)
    m = log.meta
    quirks = [f"{m['torque_off_dropped']} torque-off samples dropped", f"{m['position_spikes']} position spike(s) removed"]
    if "raw_gap_samples_dropped" in m:
        quirks.append(f"resampled from raw steps of {1000 * float(m['raw_dt_median']):.1f} ms median "
                      f"({1000 * float(m['raw_dt_max']):.1f} ms max), {m['raw_gap_samples_dropped']} samples in raw gaps dropped")
    if m.get("input_volts_unit", "1V") != "1V":
        quirks.append(f"input_volts read in {m['input_volts_unit']} units (median {m['input_volts_median']} V)")
    if model_kp is not None:
        quirks.append(f"every run's P-gain written as kp={model_kp:g} (recorded: {m['kp_recorded_by_time']})")
    return f"wrote {output}: {len(log)} samples of {len(runs)} run(s); " + "; ".join(quirks)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m lab.gap.bam`; users have `scarab log import bam` (lab.cli.log), the same job."""
    from scarabd.cliutil import UserError

    ap = argparse.ArgumentParser(prog="python -m lab.gap.bam",
                                 description="Convert Rhoban BAM pendulum runs (JSON) to one scarab-log v1 CSV.")
    ap.add_argument("runs", nargs="+", help="BAM run files (.json)")
    ap.add_argument("-o", "--output", required=True, help="scarab-log v1 CSV to write")
    ap.add_argument("--period", type=float, default=None,
                    help="resample every run onto this step (s); default: the runs' own dt, 0.005 for raw runs")
    ap.add_argument("--model-kp", type=float, default=None,
                    help="write this P-gain as every run's register (the model is not told a gain change)")
    args = ap.parse_args(argv)
    try:
        print(import_runs(args.runs, args.output, args.period, args.model_kp))
    except (UserError, BamFormatError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
