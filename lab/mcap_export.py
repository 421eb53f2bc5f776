"""MCAP recordings of scarabd telemetry -> `scarab-log v1` (DESIGN 5.1).

One row per leg per tick from /scarab/tick: `set_*` = the goals sent in that tick, `meas_*` =
the positions read in that tick, `t` = telemetry time relative to the first exported tick.
No `contact` column: the telemetry carries the estimator's contact decision, which is not
ground truth, and a log's `contact` column is ground truth by contract.

Reading never trusts the file: it goes record by record (no summary or index needed), checks
each chunk's CRC and stops at the first truncated or damaged record, keeping everything up to
the last complete chunk. Holes in the tick sequence are found from the tick numbers, so they
are reported even when the recorder's own closing notes were lost with the file's tail.
"""
from __future__ import annotations

import json
import math
import re
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from gait.robot import LEG_NAMES
from scarabd.clock import PERIOD_NS
from scarabd.recorder import TickSequence, channel_topic
from scarabd.telemetry import TOPIC_STATUS, TOPIC_TICK

JOINTS = ("coxa", "femur", "tibia")
MAX_GAPS_IN_HEADER = 20


class RecordingError(ValueError):
    """The file cannot be read as a recording at all; str() is the one line to print."""


class TickSample(NamedTuple):
    tick: int | None
    t: float | None
    values: array | None  # 18 goals then 18 positions, legs in LEG_NAMES order; None if incomplete


def _joints(v) -> list | None:
    if not isinstance(v, list) or len(v) != 3:
        return None
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        return None
    return v


def compact_tick(msg: dict) -> TickSample:
    """A tick message -> its number, time and joint values (a recording holds hours of these)."""
    k, t = msg.get("tick"), msg.get("t")
    k = k if isinstance(k, int) and not isinstance(k, bool) else None
    t = float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) else None
    legs = msg.get("legs") if isinstance(msg.get("legs"), dict) else {}
    goals, meas = [], []
    for name in LEG_NAMES:
        leg = legs.get(name) if isinstance(legs.get(name), dict) else {}
        g, m = _joints(leg.get("goal")), _joints(leg.get("measured"))
        if g is None or m is None:
            return TickSample(k, t, None)
        goals += g
        meas += m
    return TickSample(k, t, array("d", goals + meas))


@dataclass
class Recording:
    ticks: list[TickSample]  # /scarab/tick messages in file order, reduced to what the log needs
    chunks: int = 0  # complete chunks read
    complete: bool = False  # the footer was reached
    problem: str | None = None  # why reading stopped before the footer
    counts: dict[str, int] = field(default_factory=dict)  # messages per channel topic
    metadata: dict[str, dict] = field(default_factory=dict)
    hal: str | None = None  # from the first status message, if recorded


def read_recording(path: str | Path, progress=None) -> Recording:
    """Read a recording up to its end or its first damaged record; `progress(fraction)` per chunk."""
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.records import Channel, Chunk, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    where = str(path)
    try:
        f = open(path, "rb")
        head = f.read(8)
    except OSError as exc:
        raise RecordingError(f"{where}: cannot read: {exc.strerror or exc}") from None
    if len(head) < 8:
        f.close()
        raise RecordingError(f"{where}: not an MCAP file (too short)")
    size = f.seek(0, 2)
    f.seek(0)
    rec = Recording(ticks=[])
    channels: dict[int, str] = {}
    tick_topic, status_topic = channel_topic(TOPIC_TICK), channel_topic(TOPIC_STATUS)

    def take(records) -> None:
        for r in records:
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            elif isinstance(r, Message):
                topic = channels.get(r.channel_id, f"<channel {r.channel_id}>")
                rec.counts[topic] = rec.counts.get(topic, 0) + 1
                if topic == tick_topic:
                    rec.ticks.append(compact_tick(_json(r.data, where)))
                elif topic == status_topic and rec.hal is None:
                    rec.hal = _json(r.data, where).get("hal")
            elif isinstance(r, Metadata):
                rec.metadata[r.name] = dict(r.metadata)

    with f:
        # 64 MiB: far above our chunks, and a damaged length field cannot ask for gigabytes.
        reader = StreamReader(f, emit_chunks=True, record_size_limit=64 << 20)
        try:
            for r in reader.records:
                if isinstance(r, Chunk):
                    n_ticks = len(rec.ticks)
                    try:  # a chunk counts whole or not at all
                        take(breakup_chunk(r, validate_crc=True))
                    except BaseException:
                        del rec.ticks[n_ticks:]
                        raise
                    rec.chunks += 1
                    if progress is not None:
                        progress(f.tell() / size)
                elif isinstance(r, Footer):
                    rec.complete = True
                else:
                    take([r])
        except InvalidMagic:
            raise RecordingError(f"{where}: not an MCAP file") from None
        except EndOfFile:
            rec.problem = "truncated"
        except Exception as exc:  # CRC mismatch, zstd/lz4 errors, impossible lengths, bad JSON
            if f.tell() >= size:  # a record cut short by the end of the file
                rec.problem = "truncated"
            elif not rec.chunks and not rec.ticks:
                raise RecordingError(f"{where}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None
            else:
                rec.problem = f"damaged ({type(exc).__name__}: {exc})"
    if not rec.complete and rec.problem is None:
        rec.problem = "truncated"
    return rec


class _RecordDamaged(Exception):
    pass


def _json(data: bytes, where: str) -> dict:
    try:
        msg = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _RecordDamaged(f"a message is not JSON ({exc})") from None
    if not isinstance(msg, dict):
        raise _RecordDamaged("a message is not a JSON object")
    return msg


# --- ticks -> rows (pure) ------------------------------------------------------------------------


@dataclass
class TickRows:
    kept: list[TickSample]  # the exported ticks, in tick order
    ticks: int
    first_tick: int | None
    last_tick: int | None
    gaps: list[tuple[int, int]]  # (last tick before the hole, ticks missing)
    missing: int
    unusable: list[int]  # ticks with a missing or non-finite goal/position (exported as a gap)
    restarts: int  # the tick number went back: the daemon restarted during the recording
    t0: float | None = None  # telemetry time of the first row (rows' t are relative to it)

    def __len__(self) -> int:
        return len(LEG_NAMES) * len(self.kept)

    def rows(self):
        """(t, leg, set[3], meas[3]), one per leg per tick."""
        n = 3 * len(LEG_NAMES)
        for s in self.kept:
            v = s.values
            for i, name in enumerate(LEG_NAMES):
                yield s.t - self.t0, name, v[3 * i : 3 * i + 3], v[n + 3 * i : n + 3 * i + 3]


def ticks_to_rows(ticks: list[TickSample]) -> TickRows:
    """Tick samples (file order) -> the ticks to export, in tick order, and the holes between."""
    order: list[TickSample] = []
    seen: set[int] = set()
    restarts = 0
    for s in ticks:
        if s.tick is None:
            continue
        if order and s.tick < order[-1].tick:
            restarts += 1
            break  # a second daemon run: its ticks would repeat times; export the first run
        if s.tick not in seen:
            seen.add(s.tick)
            order.append(s)
    seq = TickSequence()
    kept: list[TickSample] = []
    unusable: list[int] = []
    for s in order:
        if s.values is None or s.t is None or (kept and s.t < kept[-1].t):
            unusable.append(s.tick)
            continue
        seq.see(s.tick)
        kept.append(s)
    return TickRows(kept=kept, ticks=seq.count, first_tick=seq.first, last_tick=seq.last, gaps=seq.gaps,
                    missing=seq.missing, unusable=unusable, restarts=restarts,
                    t0=kept[0].t if kept else None)


def gap_text(gaps: list[tuple[int, int]], limit: int = MAX_GAPS_IN_HEADER) -> str:
    """'1203+2,1500+1' (after tick 1203, 2 missing; ...), cut after `limit` gaps."""
    text = ",".join(f"{a}+{n}" for a, n in gaps[:limit])
    return text + (f",...({len(gaps) - limit}_more)" if len(gaps) > limit else "")


@dataclass
class ExportResult:
    rows: int
    tick_rows: TickRows
    recording: Recording
    warnings: list[str]


def export_log(mcap_path: str | Path, csv_path: str | Path, progress=None) -> ExportResult:
    """Read `mcap_path`, write `csv_path` (atomically). RecordingError when nothing is exportable.
    `progress(fraction)`: reading is the first half, writing the second."""
    from lab.logio import LogWriter

    report = progress or (lambda fraction: None)
    rec = read_recording(mcap_path, lambda x: report(0.5 * x))
    name = re.sub(r"[\s=]+", "_", Path(mcap_path).name)  # the header is key=value text
    if not rec.ticks:
        what = "" if rec.problem is None else f" (reading stopped: {rec.problem}, after {rec.chunks} complete chunks)"
        raise RecordingError(f"{mcap_path}: no {channel_topic(TOPIC_TICK)} messages to export{what}"
                             "; record with the tick topic (scarabctl record --topics tick,...)")
    tr = ticks_to_rows(rec.ticks)
    if not tr.kept:
        raise RecordingError(f"{mcap_path}: none of the {len(rec.ticks)} tick messages has goals and positions for every leg")
    warnings = []
    if rec.problem is not None:
        warnings.append(f"{name}: {rec.problem}; read up to chunk {rec.chunks} (the last complete one)")
    if tr.missing:
        first = tr.gaps[0]
        warnings.append(f"{name}: {tr.missing} ticks missing in {len(tr.gaps)} gaps between ticks "
                        f"{tr.first_tick} and {tr.last_tick} (first after tick {first[0]}: {first[1]} missing); "
                        "the header lists them (gap_list)")
    if tr.unusable:
        warnings.append(f"{name}: {len(tr.unusable)} ticks without goals/positions for every leg were left out "
                        f"(first: tick {tr.unusable[0]})")
    if tr.restarts:
        warnings.append(f"{name}: the daemon restarted during the recording; exported its first run only")
    meta = {
        "period": repr(PERIOD_NS / 1e9),
        "source": f"scarabd telemetry recording {name}",
        "hal": rec.hal or "unknown",
        "ticks": str(tr.ticks),
        "first_tick": str(tr.first_tick),
        "last_tick": str(tr.last_tick),
        "t0": repr(tr.t0),  # telemetry time of the first row: s since the daemon started (MCAP log_time)
        "missing_ticks": str(tr.missing),
        "gaps": str(len(tr.gaps)),
        "gap_list": gap_text(tr.gaps) or "none",
        "mcap": "complete" if rec.problem is None else f"{rec.problem.split(' ')[0]}_read_to_chunk_{rec.chunks}",
        "contact_column": "none (the telemetry carries only the estimator's contact decision, not ground truth)",
    }
    with LogWriter(csv_path, JOINTS, meta, with_leg=True) as w:
        every = max(1, len(tr) // 100)
        for i, (t, leg, goal, meas) in enumerate(tr.rows()):
            w.write_row(t, goal, meas, leg=leg)
            if i % every == 0:
                report(0.5 + 0.5 * i / len(tr))
    return ExportResult(rows=len(tr), tick_rows=tr, recording=rec, warnings=warnings)


__all__ = ["RecordingError", "Recording", "TickSample", "compact_tick", "read_recording", "ticks_to_rows", "export_log"]
