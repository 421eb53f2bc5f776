"""scarab-log v1 (DESIGN 5.1): round trips, every kind of malformed input, atomic writing."""
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lab.logio import JointLog, LogFormatError, LogWriter, parse_log, read_log, write_log

JOINTS = ("coxa", "femur", "tibia")
HEADER = "# scarab-log v1 period=0.01 source=emulator world, seed 3 run=7"
COLUMNS = "t,leg,set_coxa,set_femur,set_tibia,meas_coxa,meas_femur,meas_tibia,contact"
ROW0 = "0.00,LF,0.0012,-0.3011,0.4020,0.0010,-0.3102,0.4101,0"
ROW1 = "0.01,LF,0.0022,-0.3001,0.4030,0.0012,-0.3100,0.4104,1"


def _log(n=20, legs=("LF",), contact=True, joints=JOINTS, gap_at=None, seed=0):
    rng = np.random.default_rng(seed)
    t = np.repeat(np.arange(n) * 0.01, len(legs))
    if gap_at is not None:
        t[gap_at * len(legs):] += 0.5
    m = len(t)
    return JointLog(
        {"period": "0.01", "source": "unit test"}, t, np.array(list(legs) * n, dtype="<U2"), joints,
        rng.normal(size=(m, len(joints))), rng.normal(size=(m, len(joints))),
        rng.random(m) < 0.3 if contact else None,
    )


def _same(a: JointLog, b: JointLog):
    assert a.joints == b.joints and a.meta == b.meta
    for name in ("t", "set", "meas", "leg", "contact"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert np.array_equal(x, y), name


def test_the_design_example_parses():
    log = parse_log([HEADER, COLUMNS, ROW0, ROW1])
    assert log.meta == {"period": "0.01", "source": "emulator world, seed 3", "run": "7"}
    assert log.period == 0.01 and log.joints == JOINTS
    assert log.leg.tolist() == ["LF", "LF"] and log.contact.tolist() == [False, True]
    assert log.set[0].tolist() == [0.0012, -0.3011, 0.4020]
    assert log.meas[1].tolist() == [0.0012, -0.3100, 0.4104]


def test_a_log_round_trips_exactly(tmp_path):
    log = _log(legs=("LF", "RM", "RR"))
    path = tmp_path / "a.csv"
    write_log(path, log)
    _same(read_log(path), log)
    assert [p.name for p in tmp_path.iterdir()] == ["a.csv"]  # no temporary file left


@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=1, max_size=30))
@settings(max_examples=40, deadline=None)
def test_any_finite_values_round_trip(tmp_path_factory, pairs):
    v = np.array(pairs)
    log = JointLog({"period": "0.01", "source": "prop"}, np.arange(len(v)) * 0.01, None, ("arm",),
                   v[:, :1], v[:, 1:])
    path = tmp_path_factory.mktemp("rt") / "p.csv"
    write_log(path, log)
    _same(read_log(path), log)


def test_bench_log_without_leg_or_contact_and_with_extra_columns():
    text = [
        "# scarab-log v1 period=0.005 source=bench",
        "# a comment line",
        "load_arm,t,meas_arm,set_arm,temperature",
        "0.1,0.000,0.50,0.52,31",
        "# another comment",
        "",
        "0.2,0.005,0.51,0.53,31",
    ]
    log = parse_log(text)
    assert log.leg is None and log.contact is None and log.joints == ("arm",)
    assert log.set[:, 0].tolist() == [0.52, 0.53] and log.meas[:, 0].tolist() == [0.50, 0.51]
    assert log.period == 0.005


def test_segments_split_at_gaps_and_select_leg():
    log = _log(n=30, legs=("LF", "RR"), gap_at=12)
    with pytest.raises(ValueError, match="select one leg"):
        log.segment_bounds()
    lf = log.select_leg("LF")
    assert len(lf) == 30 and set(lf.leg.tolist()) == {"LF"}
    assert lf.segment_bounds() == [(0, 12), (12, 30)]
    assert [len(s) for s in lf.segments()] == [12, 18]
    assert log.legs() == ("LF", "RR")
    # a repeated sample also ends a run: no window may treat it as a tick
    t = np.array([0.0, 0.01, 0.01, 0.02, 0.03])
    rep = JointLog({"period": "0.01", "source": "x"}, t, None, ("arm",), np.zeros((5, 1)), np.zeros((5, 1)))
    assert rep.segment_bounds() == [(0, 2), (2, 5)]



def test_one_leg_picks_the_leg_a_job_works_on():
    both = _log(n=10, legs=("LF", "RR"))
    with pytest.raises(ValueError, match="the log holds legs LF, RR; say which one to fit"):
        both.one_leg(None, "to fit")
    rr, leg = both.one_leg("RR", "to fit")
    assert leg == "RR" and len(rr) == 10 and set(rr.leg.tolist()) == {"RR"}
    lf = _log(n=10)
    got, leg = lf.one_leg(None, "to fit")
    assert got is lf and leg == "LF"
    bench = JointLog({"period": "0.01", "source": "x"}, np.arange(3) * 0.01, None, ("arm",),
                     np.zeros((3, 1)), np.zeros((3, 1)))
    got, leg = bench.one_leg(None, "to fit")
    assert got is bench and leg is None

BAD_ROWS = [
    ("0.01,LF,0.1,0.2,0.3,0.1,0.2,0.3", "missing values"),
    ("0.01,LF,0.1,0.2,0.3,0.1,0.2,0.3,0,9", "extra values"),
    ("0.01,LF,0.1,,0.3,0.1,0.2,0.3,0", "missing value in column 'set_femur'"),
    ("0.01,LF,0.1,abc,0.3,0.1,0.2,0.3,0", "non-numeric value 'abc' in column 'set_femur'"),
    ("0.01,LF,0.1,0.2,0.3,0.1,1_0,0.3,0", "non-numeric value '1_0'"),
    ("0.01,LF,0.1,0.2,0.3,nan,0.2,0.3,0", "non-finite value 'nan' in column 'meas_coxa'"),
    ("0.01,LF,0.1,0.2,-inf,0.1,0.2,0.3,0", "non-finite value '-inf'"),
    ("-0.01,LF,0.1,0.2,0.3,0.1,0.2,0.3,0", "t decreases"),
    ("0.01,XX,0.1,0.2,0.3,0.1,0.2,0.3,0", "unknown leg 'XX'"),
    ("0.01,,0.1,0.2,0.3,0.1,0.2,0.3,0", "missing value in column 'leg'"),
    ("0.01,LF,0.1,0.2,0.3,0.1,0.2,0.3,2", "contact must be 0 or 1"),
    ("0.01,LF,0.1,0.2,0.3,0.1,0.2,0.3,yes", "non-numeric value 'yes' in column 'contact'"),
]


@pytest.mark.parametrize("row, message", BAD_ROWS)
def test_every_malformed_row_is_rejected_with_its_line_number(row, message):
    lines = [HEADER, "# comment", COLUMNS, ROW0, ROW1, row, ROW1]
    with pytest.raises(LogFormatError) as info:
        parse_log(lines, "x.csv")
    assert str(info.value).startswith("x.csv:6: ")
    assert message in str(info.value)
    assert info.value.line == 6


BAD_FILES = [
    ([], 1, "empty file"),
    (["t,set_a,meas_a", "0,1,1"], 1, "not a scarab-log file"),
    (["# other-log v1 period=0.01 source=x", COLUMNS], 1, "not a scarab-log file"),
    (["# scarab-log v2 period=0.01 source=x", COLUMNS], 1, "unsupported format version 'v2'"),
    (["# scarab-log v1 source=x", COLUMNS], 1, "lacks period="),
    (["# scarab-log v1 period=0.01", COLUMNS], 1, "lacks source="),
    (["# scarab-log v1 period=-1 source=x", COLUMNS], 1, "positive number"),
    (["# scarab-log v1 period=0.01 source=x"], 1, "no column header"),
    (["# scarab-log v1 period=0.01 source=x", "t,set_a,set_b,meas_a"], 2, "set_b without meas_b"),
    (["# scarab-log v1 period=0.01 source=x", "t,set_a,meas_a,meas_c"], 2, "meas_c without set_c"),
    (["# scarab-log v1 period=0.01 source=x", "set_a,meas_a"], 2, "no 't' column"),
    (["# scarab-log v1 period=0.01 source=x", "t,leg,contact"], 2, "no joint columns"),
    (["# scarab-log v1 period=0.01 source=x", "t,set_a,meas_a,set_a"], 2, "appears twice"),
]


@pytest.mark.parametrize("lines, line, message", BAD_FILES)
def test_foreign_or_broken_headers_are_rejected(lines, line, message):
    with pytest.raises(LogFormatError) as info:
        parse_log(lines, "y.csv")
    assert str(info.value).startswith(f"y.csv:{line}: ") and message in str(info.value)


def test_unreadable_and_binary_files(tmp_path):
    with pytest.raises(LogFormatError, match="cannot read"):
        read_log(tmp_path / "absent.csv")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\x80\x04\x95 pickle-ish \xff\xfe")
    with pytest.raises(LogFormatError, match="bin.csv:1:"):
        read_log(p)


def test_writer_is_atomic_and_validates(tmp_path):
    path = tmp_path / "big.csv"
    path.write_text("old content\n")
    with pytest.raises(RuntimeError):
        with LogWriter(path, JOINTS, {"period": 0.01, "source": "stream"}, with_leg=True) as w:
            for k in range(100):
                w.write_row(k * 0.01, [0, 0, 0], [0, 0, 0], leg="LM")
            raise RuntimeError("collector crashed")
    assert path.read_text() == "old content\n"  # untouched
    assert sorted(os.listdir(tmp_path)) == ["big.csv"]  # and no temporary file

    with LogWriter(path, JOINTS, {"period": 0.01, "source": "stream"}, with_leg=True, with_contact=True) as w:
        w.write_row(0.0, [0, 0, 0], [0, 0, 0], leg="LM", contact=False)
        with pytest.raises(ValueError, match="non-finite"):
            w.write_row(0.01, [0, np.nan, 0], [0, 0, 0], leg="LM", contact=False)
        with pytest.raises(ValueError, match="unknown leg"):
            w.write_row(0.01, [0, 0, 0], [0, 0, 0], leg="ZZ", contact=False)
        w.write_row(0.01, [0, 0, 0], [0, 0, 0], leg="LM", contact=True)
        with pytest.raises(ValueError, match="t decreases"):
            w.write_row(0.0, [0, 0, 0], [0, 0, 0], leg="LM", contact=False)
    log = read_log(path)
    assert len(log) == 2 and log.contact.tolist() == [False, True]
    assert log.meta == {"period": "0.01", "source": "stream"}


def test_writer_refuses_metadata_that_would_not_read_back(tmp_path):
    with pytest.raises(ValueError, match="lacks source"):
        LogWriter(tmp_path / "m.csv", JOINTS, {"period": 0.01})
    with pytest.raises(ValueError, match="does not survive"):
        LogWriter(tmp_path / "m.csv", JOINTS, {"period": 0.01, "source": "a run=2"})
    assert list(tmp_path.iterdir()) == []


def test_sha256_depends_on_data_only():
    a, b = _log(seed=1), _log(seed=1)
    assert a.sha256() == b.sha256()
    c = a.take(np.arange(len(a)))  # a copy
    c.meas[3, 1] += 1e-12
    assert c.sha256() != a.sha256()
