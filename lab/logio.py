"""Reader and writer of `scarab-log v1`, the joint-data interchange format (DESIGN section 5.1).

    # scarab-log v1 period=0.01 source=<free text> [key=value ...]
    t,leg,set_coxa,set_femur,set_tibia,meas_coxa,meas_femur,meas_tibia,contact
    0.00,LF,0.0012,-0.3011,0.4020,0.0010,-0.3102,0.4101,0

Header: the first line. `period` (s, > 0) and `source` are required; values run to the next
`key=` token, so `source` may contain spaces. Columns: `t` and one `set_<j>`/`meas_<j>` pair
per joint of the plant, in any order; `leg` and `contact` are optional; unknown columns and `#`
lines after the first are ignored. Row `k` holds the goal sent in tick k and the position
read in tick k, so meas[k] is the response to set[k-1] (the timing the estimators rely on).

Parsing is pure (`parse_log` takes lines); `read_log`/`write_log`/`LogWriter` do the file I/O.
Writing goes through a temporary file renamed into place, so a crash never leaves a partial log.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from gait.robot import LEG_NAMES

MAGIC = "scarab-log"
VERSION = "v1"
REQUIRED_KEYS = ("period", "source")
GAP_FACTOR = 1.5  # a step longer than 1.5 periods (a lost tick or more) splits segments

_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_JOINT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class LogFormatError(ValueError):
    """A log that does not follow scarab-log v1; str() is `path:line: message`."""

    def __init__(self, where: str, line: int | None, message: str):
        super().__init__(f"{where}:{line}: {message}" if line is not None else f"{where}: {message}")
        self.where, self.line, self.message = where, line, message


# --- the data ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointLog:
    meta: dict[str, str]  # header key=value pairs, `period` and `source` included
    t: np.ndarray  # (N,) s, non-decreasing
    leg: np.ndarray | None  # (N,) leg names, or None for a single-leg/bench log
    joints: tuple[str, ...]
    set: np.ndarray  # (N, J) goals, rad
    meas: np.ndarray  # (N, J) measured positions, rad
    contact: np.ndarray | None = None  # (N,) bool ground truth, evaluation only

    def __post_init__(self):
        n, j = len(self.t), len(self.joints)
        if self.set.shape != (n, j) or self.meas.shape != (n, j):
            raise ValueError(f"set/meas must be ({n}, {j}), got {self.set.shape} and {self.meas.shape}")
        for name in ("leg", "contact"):
            v = getattr(self, name)
            if v is not None and v.shape != (n,):
                raise ValueError(f"{name} must be ({n},), got {v.shape}")
        period = self.meta.get("period")
        try:
            ok = period is not None and math.isfinite(float(period)) and float(period) > 0
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"meta['period'] must be a positive number, got {period!r}")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def period(self) -> float:
        return float(self.meta["period"])

    def legs(self) -> tuple[str, ...]:
        """Legs present, in the canonical order (empty for a log without a leg column)."""
        if self.leg is None:
            return ()
        present = set(np.unique(self.leg).tolist())
        return tuple(name for name in LEG_NAMES if name in present)

    def take(self, index) -> "JointLog":
        """Rows selected by a slice, index array or boolean mask."""
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return JointLog(dict(self.meta), self.t[index], pick(self.leg), self.joints,
                        self.set[index], self.meas[index], pick(self.contact))

    def select_leg(self, name: str) -> "JointLog":
        """The rows of one leg. A log without a leg column is taken to be that leg's."""
        if name not in LEG_NAMES:
            raise ValueError(f"unknown leg {name!r}; legs are {', '.join(LEG_NAMES)}")
        if self.leg is None:
            return self
        return self.take(self.leg == name)

    def one_leg(self, leg: str | None, purpose: str) -> tuple["JointLog", str | None]:
        """(rows, leg name) of the one leg a job works on: `leg` if given, else the log's only
        leg (None for a log without a leg column). A log of several legs needs `leg`; the
        ValueError says which one to pick for what (`purpose`, e.g. "to fit")."""
        legs = self.legs()
        if leg is None and len(legs) > 1:
            raise ValueError(f"the log holds legs {', '.join(legs)}; say which one {purpose}")
        if leg is not None:
            return self.select_leg(leg), leg
        return self, (legs[0] if legs else None)

    def segment_bounds(self, gap_factor: float = GAP_FACTOR) -> list[tuple[int, int]]:
        """[start, stop) of the runs of consecutive ticks. A step outside
        (period/gap_factor, period*gap_factor) - a lost tick, a pause between recordings, a
        repeated sample - ends a run, so no history window ever spans a gap."""
        if len(self.legs()) > 1:
            raise ValueError("the log interleaves several legs; select one leg first")
        n = len(self.t)
        if n == 0:
            return []
        dt = np.diff(self.t)
        p = self.period
        breaks = np.flatnonzero((dt > p * gap_factor) | (dt < p / gap_factor)) + 1
        edges = [0, *breaks.tolist(), n]
        return [(a, b) for a, b in zip(edges[:-1], edges[1:])]

    def segments(self, gap_factor: float = GAP_FACTOR) -> list["JointLog"]:
        return [self.take(slice(a, b)) for a, b in self.segment_bounds(gap_factor)]

    def sha256(self) -> str:
        """Content hash of the data (not of the file's formatting): joints, t, leg, set, meas."""
        h = hashlib.sha256()
        h.update((",".join(self.joints) + "\n").encode())
        for a in (self.t, self.set, self.meas):
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
        if self.leg is not None:
            h.update(",".join(self.leg.tolist()).encode())
        return h.hexdigest()


# --- header ----------------------------------------------------------------------------------


def format_header(meta: Mapping[str, str]) -> str:
    """The first line for `meta`; raises ValueError for metadata that would not read back."""
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ValueError(f"log metadata lacks {', '.join(missing)}")
    keys = list(REQUIRED_KEYS) + [k for k in meta if k not in REQUIRED_KEYS]
    values = {k: " ".join(str(meta[k]).split()) for k in keys}  # free text: runs of blanks -> one
    line = f"# {MAGIC} {VERSION} " + " ".join(f"{k}={values[k]}" for k in keys)
    try:
        back = parse_header(line, "<metadata>")
    except LogFormatError as exc:
        raise ValueError(f"log metadata {dict(meta)!r}: {exc.message}") from None
    if back != values:
        raise ValueError(
            f"log metadata {dict(meta)!r} does not survive the header format "
            "(values may not contain newlines or ' key=' tokens; keys are identifiers)"
        )
    return line


def parse_header(line: str, where: str) -> dict[str, str]:
    line = line.rstrip("\r\n")
    tokens = line.split()
    if len(tokens) < 2 or tokens[0] != "#" or tokens[1] != MAGIC:
        raise LogFormatError(where, 1, f"not a scarab-log file: the first line must start with '# {MAGIC} {VERSION}'")
    if len(tokens) < 3 or tokens[2] != VERSION:
        found = tokens[2] if len(tokens) > 2 else "nothing"
        raise LogFormatError(where, 1, f"unsupported format version {found!r}; this reader reads {MAGIC} {VERSION}")
    meta: dict[str, str] = {}
    key = None
    for tok in tokens[3:]:
        k, eq, v = tok.partition("=")
        if eq and _KEY.fullmatch(k):
            if k in meta:
                raise LogFormatError(where, 1, f"header key {k!r} given twice")
            key = k
            meta[k] = v
        elif key is None:
            raise LogFormatError(where, 1, f"header token {tok!r} is not key=value")
        else:
            meta[key] = f"{meta[key]} {tok}"  # free text runs on to the next key
    for k in REQUIRED_KEYS:
        if k not in meta:
            raise LogFormatError(where, 1, f"header lacks {k}=")
    try:
        period = float(meta["period"])
    except ValueError:
        period = math.nan
    if not (math.isfinite(period) and period > 0):
        raise LogFormatError(where, 1, f"period={meta['period']!r} must be a positive number of seconds")
    return meta


# --- columns -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Columns:
    t: int
    leg: int | None
    set: tuple[int, ...]
    meas: tuple[int, ...]
    contact: int | None
    joints: tuple[str, ...]
    width: int


def _parse_columns(line: str, where: str, lineno: int) -> _Columns:
    names = [c.strip() for c in line.rstrip("\r\n").split(",")]
    seen: set[str] = set()
    for name in names:
        if not name:
            raise LogFormatError(where, lineno, "empty column name in the column header")
        if name in seen:
            raise LogFormatError(where, lineno, f"column {name!r} appears twice")
        seen.add(name)
    if "t" not in seen:
        raise LogFormatError(where, lineno, f"no 't' column (columns: {','.join(names)})")
    set_joints = [n[4:] for n in names if n.startswith("set_")]
    meas_joints = [n[5:] for n in names if n.startswith("meas_")]
    for j in set_joints + meas_joints:
        if not _JOINT.fullmatch(j):
            raise LogFormatError(where, lineno, f"joint name {j!r} is not an identifier")
    if set(set_joints) != set(meas_joints):
        only_set = sorted(set(set_joints) - set(meas_joints))
        only_meas = sorted(set(meas_joints) - set(set_joints))
        parts = [f"set_{j} without meas_{j}" for j in only_set] + [f"meas_{j} without set_{j}" for j in only_meas]
        raise LogFormatError(where, lineno, "set/meas columns do not match: " + "; ".join(parts))
    if not set_joints:
        raise LogFormatError(where, lineno, "no joint columns (expected set_<joint> and meas_<joint>)")
    joints = tuple(set_joints)
    idx = {n: i for i, n in enumerate(names)}
    return _Columns(
        t=idx["t"], leg=idx.get("leg"),
        set=tuple(idx[f"set_{j}"] for j in joints), meas=tuple(idx[f"meas_{j}"] for j in joints),
        contact=idx.get("contact"), joints=joints, width=len(names),
    )


def _number(text: str, column: str, where: str, lineno: int) -> float:
    s = text.strip()
    if not s:
        raise LogFormatError(where, lineno, f"missing value in column {column!r}")
    if _NUMBER.fullmatch(s):
        return float(s)
    if _NON_FINITE.fullmatch(s):
        raise LogFormatError(where, lineno, f"non-finite value {s!r} in column {column!r}")
    raise LogFormatError(where, lineno, f"non-numeric value {s!r} in column {column!r}")


# --- reading -------------------------------------------------------------------------------


def parse_log(lines: Iterable[str], where: str = "<log>") -> JointLog:
    """Parse scarab-log v1 text (an iterable of lines). Raises LogFormatError."""
    it: Iterator[tuple[int, str]] = enumerate(lines, start=1)
    first = next(it, None)
    if first is None:
        raise LogFormatError(where, 1, "empty file: expected the '# scarab-log v1 ...' header")
    meta = parse_header(first[1], where)
    cols = None
    for lineno, line in it:
        s = line.strip()
        if s and not s.startswith("#"):
            cols = _parse_columns(line, where, lineno)
            break
    if cols is None:
        raise LogFormatError(where, 1, "no column header line after the '# scarab-log' line")

    names = ["t"] + [f"set_{j}" for j in cols.joints] + [f"meas_{j}" for j in cols.joints]
    num_idx = (cols.t, *cols.set, *cols.meas)
    rows: list[list[float]] = []
    legs: list[str] = []
    contacts: list[bool] = []
    last_t = -math.inf
    for lineno, line in it:
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = s.split(",")
        if len(fields) != cols.width:
            what = "missing values" if len(fields) < cols.width else "extra values"
            raise LogFormatError(where, lineno, f"{what}: {len(fields)} fields, the column header has {cols.width}")
        row = [_number(fields[i], n, where, lineno) for i, n in zip(num_idx, names)]
        if row[0] < last_t:
            raise LogFormatError(where, lineno, f"t decreases: {row[0]!r} after {last_t!r}")
        last_t = row[0]
        if cols.leg is not None:
            name = fields[cols.leg].strip()
            if not name:
                raise LogFormatError(where, lineno, "missing value in column 'leg'")
            if name not in LEG_NAMES:
                raise LogFormatError(where, lineno, f"unknown leg {name!r}; legs are {', '.join(LEG_NAMES)}")
            legs.append(name)
        if cols.contact is not None:
            c = _number(fields[cols.contact], "contact", where, lineno)
            if c not in (0.0, 1.0):
                raise LogFormatError(where, lineno, f"contact must be 0 or 1, got {fields[cols.contact].strip()!r}")
            contacts.append(c == 1.0)
        rows.append(row)

    j = len(cols.joints)
    data = np.array(rows, dtype=float).reshape(len(rows), 1 + 2 * j)
    return JointLog(
        meta=meta,
        t=data[:, 0].copy(),
        leg=np.array(legs, dtype="<U2") if cols.leg is not None else None,
        joints=cols.joints,
        set=data[:, 1 : 1 + j].copy(),
        meas=data[:, 1 + j :].copy(),
        contact=np.array(contacts, dtype=bool) if cols.contact is not None else None,
    )


def read_log(path: str | Path) -> JointLog:
    """Read a scarab-log v1 file. Raises LogFormatError (also for unreadable files)."""
    where = str(path)
    try:
        with open(path, encoding="utf-8", newline="") as f:
            return parse_log(f, where)
    except UnicodeDecodeError as exc:
        raise LogFormatError(where, 1, f"not a text file ({exc.reason})") from None
    except OSError as exc:
        raise LogFormatError(where, None, f"cannot read: {exc.strerror or exc}") from None


# --- writing -------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


class LogWriter:
    """Streams rows to `path` through a temporary file; `close()` renames it into place.

    Use as a context manager: an exception inside the block discards the temporary file, so
    the destination is either the complete log or untouched. Rows are validated as they are
    written (the reader's rules), so a written log always reads back.
    """

    def __init__(self, path: str | Path, joints: Iterable[str], meta: Mapping[str, str], *,
                 with_leg: bool = False, with_contact: bool = False):
        self.path = Path(path)
        self.joints = tuple(joints)
        if not self.joints or any(not _JOINT.fullmatch(j) for j in self.joints) or len(set(self.joints)) != len(self.joints):
            raise ValueError(f"joints must be distinct identifiers, got {self.joints!r}")
        self.with_leg, self.with_contact = with_leg, with_contact
        header = format_header(meta)
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path}: directory {self.path.parent} does not exist")
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        self._f = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        cols = ["t"] + (["leg"] if with_leg else []) + [f"set_{j}" for j in self.joints]
        cols += [f"meas_{j}" for j in self.joints] + (["contact"] if with_contact else [])
        self._f.write(header + "\n" + ",".join(cols) + "\n")
        self._last_t = -math.inf
        self.rows = 0

    def write_row(self, t: float, set_q, meas_q, *, leg: str | None = None, contact: bool | None = None) -> None:
        set_q = np.asarray(set_q, dtype=float).reshape(-1)
        meas_q = np.asarray(meas_q, dtype=float).reshape(-1)
        j = len(self.joints)
        if set_q.shape != (j,) or meas_q.shape != (j,):
            raise ValueError(f"row {self.rows}: expected {j} set and {j} meas values")
        if not (math.isfinite(t) and np.isfinite(set_q).all() and np.isfinite(meas_q).all()):
            raise ValueError(f"row {self.rows}: non-finite value")
        if t < self._last_t:
            raise ValueError(f"row {self.rows}: t decreases ({t!r} after {self._last_t!r})")
        fields = [_fmt(t)]
        if self.with_leg:
            if leg not in LEG_NAMES:
                raise ValueError(f"row {self.rows}: unknown leg {leg!r}")
            fields.append(leg)
        elif leg is not None:
            raise ValueError("this log has no leg column")
        fields += [_fmt(v) for v in set_q] + [_fmt(v) for v in meas_q]
        if self.with_contact:
            if contact is None:
                raise ValueError(f"row {self.rows}: contact missing")
            fields.append("1" if contact else "0")
        self._f.write(",".join(fields) + "\n")
        self._last_t = t
        self.rows += 1

    def write_log(self, log: JointLog) -> None:
        """Append all rows of `log` (its joints must match the writer's)."""
        if log.joints != self.joints:
            raise ValueError(f"log joints {log.joints} differ from the writer's {self.joints}")
        for k in range(len(log)):
            self.write_row(
                float(log.t[k]), log.set[k], log.meas[k],
                leg=None if log.leg is None else str(log.leg[k]),
                contact=None if log.contact is None else bool(log.contact[k]),
            )

    def close(self) -> None:
        """Flush, fsync and rename into place."""
        if self._f.closed:
            return
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Discard everything written; the destination is left as it was."""
        if not self._f.closed:
            self._f.close()
        Path(self._tmp).unlink(missing_ok=True)

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_log(path: str | Path, log: JointLog) -> None:
    """Write a whole log atomically."""
    with LogWriter(path, log.joints, log.meta, with_leg=log.leg is not None,
                   with_contact=log.contact is not None) as w:
        w.write_log(log)
