"""The Dynamixel Wizard CSV importer (lab.gap.wizard_csv, `scarab log import wizard`): synthetic
exports with each quirk made here, and the real AX-12A recordings when they are present (they
are read where they lie, never copied into the repository: no license)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hal.ax12 import CENTER_TICK, RAD_PER_TICK
from lab.gap.wizard_csv import (WizardFormatError, estimate_goal, parse_wizard_csv, read_wizard_csv,
                                recordings_to_log)
from lab.logio import read_log

HEADER = ["DYNAMIXEL Graph,2", "AX-12A,12", "ItemCount,1", "Present Position,#ffff00,0,1,0", "Time[ms],Present Position"]


def _response(t_ms: np.ndarray, start_ms: float = 1500.0, goal: float = 500.0) -> np.ndarray:
    """A damped second-order step from 0 that overshoots, dips below and comes to rest at 499."""
    u = np.maximum(t_ms - start_ms, 0.0) / 1000.0
    zeta, wn = 0.55, 14.0
    wd = wn * math.sqrt(1 - zeta ** 2)
    x = 1 - np.exp(-zeta * wn * u) * (np.cos(wd * u) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * u))
    return np.floor((goal - 1) * x + 0.5).astype(int)


def _rows(t_ms=None) -> list[str]:
    t_ms = np.arange(0, 4800, 16) if t_ms is None else t_ms
    return [f"{t},{x}" for t, x in zip(t_ms, _response(t_ms.astype(float)))]


def test_a_clean_export_is_read_in_full():
    rec = parse_wizard_csv(HEADER + _rows(), "clean.csv")
    assert (rec.model, rec.model_number) == ("AX-12A", 12)
    assert rec.rows_read == len(rec.t) == 300 and rec.dropped == ()
    assert rec.t[1] == pytest.approx(0.016) and np.all(np.diff(rec.t) > 0)
    assert rec.ticks[0] == 0 and rec.ticks[-1] == 499


def test_each_quirk_is_dropped_and_counted_with_its_line():
    rows = _rows()
    rows.insert(100, "8")  # a row broken across two lines: its tail ...
    rows.insert(101, ",499")  # ... and a row without its time
    rows.insert(150, "4242,12,7")  # three fields
    rows.insert(200, "71,498")  # a bogus small time after seconds of recording
    rows.insert(250, "3990,2000")  # a position no AX-12 reports
    rows.insert(260, "")  # a blank line is not a row
    rec = parse_wizard_csv(HEADER + rows, "quirks.csv")
    by_reason = {(d.reason, d.line, d.text) for d in rec.dropped}
    first = len(HEADER) + 1  # line number of the first data row
    assert by_reason == {("broken", first + 100, "8"), ("broken", first + 101, ",499"),
                         ("broken", first + 150, "4242,12,7"), ("backwards", first + 200, "71,498"),
                         ("out_of_range", first + 250, "3990,2000")}
    assert rec.dropped_count("broken") == 3 and rec.dropped_count("backwards") == 1
    assert rec.rows_read == 305 and len(rec.t) == 300  # the blank line is not counted, the good rows all kept
    assert np.all(np.diff(rec.t) > 0)
    clean = parse_wizard_csv(HEADER + _rows(), "clean.csv")
    np.testing.assert_array_equal(rec.ticks, clean.ticks)


def test_a_row_after_a_bogus_time_is_kept():
    rows = _rows()
    rows.insert(200, "71,498")
    rec = parse_wizard_csv(HEADER + rows, "x.csv")
    assert rec.dropped_count("backwards") == 1 and len(rec.t) == 300  # only the bogus row goes


@pytest.mark.parametrize("lines,message", [
    ([], "empty file"),
    (["", "  "], "empty file"),
    (["# scarab-log v1 period=0.01 source=x", "t,set_arm,meas_arm"], "not a Dynamixel Wizard graph export"),
    (HEADER[:3], "the header ends after 3 line(s)"),
    ([HEADER[0], "AX-12A", *HEADER[2:]] + _rows(), ":2: expected '<model>,<model number>'"),
    ([*HEADER[:2], "ItemCount,2", *HEADER[3:]] + _rows(), "2 graphed items"),
    ([*HEADER[:3], "Present Speed,#ff0000,0,1,0", "Time[ms],Present Speed"] + _rows(),
     "the graphed item is 'Present Speed'"),
    ([*HEADER[:4], "Time,Position"] + _rows(), ":5: expected columns"),
    (HEADER + ["0,1"], "1 usable row(s) of 1"),
    (HEADER + ["0,1", "16,1"] + ["x,y"] * 5, "7 rows are broken or out of order"),
])
def test_a_bad_file_is_one_clear_error(lines, message):
    with pytest.raises(WizardFormatError, match=None) as info:
        parse_wizard_csv(lines, "bad.csv")
    assert message in str(info.value) and str(info.value).startswith("bad.csv")


def test_the_log_holds_the_step_at_its_motion_start_and_estimates_the_goal():
    rec = parse_wizard_csv(HEADER + _rows(), "a.csv")
    log, (run,) = recordings_to_log([rec], period=0.005)
    assert log.joints == ("arm",) and log.leg is None and log.period == 0.005
    resp = run.response
    assert resp.motion_start == pytest.approx(1.5, abs=0.01)  # where _response starts
    # the trace undershoots 499 after its peak, so it came to rest moving up: goal = 499 + margin
    assert run.goal.goal == 500 and run.goal.approach == 1 and run.goal.source == "estimated"
    assert log.meta["goal_ticks"] == "500" and log.meta["goal_from"].startswith("estimated")
    ticks = log.set[:, 0] / RAD_PER_TICK + CENTER_TICK
    assert set(np.round(ticks).astype(int)) == {0, 500}
    step_row = int(np.argmax(ticks > 250))
    assert log.t[step_row] == pytest.approx(run.step_at, abs=0.005)
    np.testing.assert_allclose(log.meas[0, 0], (0 - CENTER_TICK) * RAD_PER_TICK)
    assert log.meta["rows_read"] == "300" and log.meta["broken_rows_dropped"] == "0"


def test_the_goal_can_be_given_and_runs_are_trimmed_and_kept_apart():
    a = parse_wizard_csv(HEADER + _rows(), "a.csv")
    b = parse_wizard_csv(HEADER + _rows() + ["4810,8"], "b.csv")
    log, runs = recordings_to_log([a, b], period=0.01, goal=499, before=0.2, after=1.0)
    assert [r.goal.goal for r in runs] == [499, 499] and log.meta["goal_from"] == "given"
    assert len(log.segment_bounds()) == 2  # a hole between the runs: never one replay segment
    first = log.take(slice(*log.segment_bounds()[0]))
    assert first.t[-1] - first.t[0] == pytest.approx(1.2, abs=0.011)  # 0.2 s before, 1 s after
    assert log.meta["source"] == "Dynamixel Wizard a.csv b.csv"


def test_goal_estimate_from_above_when_the_trace_only_overshoots():
    t = np.arange(0, 4000, 16) / 1000.0
    x = np.where(t < 1.0, 0, np.where(t < 1.4, 520, 501)).astype(float)  # overshoots, settles from above
    x[(t >= 1.0) & (t < 1.3)] = np.linspace(0, 520, int(((t >= 1.0) & (t < 1.3)).sum()))
    rec = parse_wizard_csv(HEADER + [f"{int(round(1000 * tt))},{int(v)}" for tt, v in zip(t, x)], "o.csv")
    g = estimate_goal(rec.t, rec.ticks, rec.step())
    assert (g.goal, g.approach) == (500, -1)


def test_scarab_log_import_wizard(tmp_path, scarab, error_line):
    f = tmp_path / "run.csv"
    f.write_text("\n".join(HEADER + _rows()[:150] + ["8"] + _rows()[150:]) + "\n")
    out = tmp_path / "log.csv"
    assert scarab("log", "import", "wizard", f, "-o", out, "--before", "0.3") == 0
    log = read_log(out)
    assert log.joints == ("arm",) and log.meta["broken_rows_dropped"] == "1"
    assert log.t[-1] - log.t[0] == pytest.approx(4.784 - 1.5 + 0.3, abs=0.02)  # the last row at 4784 ms
    assert scarab("log", "import", "wizard", f, "-o", tmp_path / "g.csv", "--goal", "499") == 0
    assert read_log(tmp_path / "g.csv").meta["goal_ticks"] == "499"


@pytest.mark.parametrize("content,message", [
    ("", "empty file"),
    ("# scarab-log v1 period=0.01 source=x\nt,set_arm,meas_arm\n0,0,0\n", "not a Dynamixel Wizard graph export"),
    ("\n".join(HEADER + [f"{16 * i},{37}" for i in range(200)]), "no position step to import"),
    ("\n".join(HEADER + [f"{16 * i},{0 if i < 5 else 400}" for i in range(200)]), "no rest before the motion"),
])
def test_scarab_log_import_wizard_bad_input_is_one_line_and_exit_2(tmp_path, scarab, error_line, content, message):
    f = tmp_path / "in.csv"
    f.write_text(content)
    out = tmp_path / "out.csv"
    assert scarab("log", "import", "wizard", f, "-o", out) == 2
    assert message in error_line()
    assert not out.exists()


def test_scarab_log_import_options_are_checked(tmp_path, scarab, error_line):
    f = tmp_path / "run.csv"
    f.write_text("\n".join(HEADER + _rows()))
    assert scarab("log", "import", "wizard", f, "-o", tmp_path / "x.csv", "--goal", "2000") == 2
    assert "--goal must be in 0..1023" in error_line()
    assert scarab("log", "import", "wizard", f, "-o", tmp_path / "x.csv", "--before", "-1") == 2
    assert "--before must be >= 0" in error_line()
    assert scarab("log", "import", "bam", f, "-o", tmp_path / "x.csv", "--goal", "500") == 2
    assert "--goal: only for wizard" in error_line()
    assert not (tmp_path / "x.csv").exists()


# --- the real recordings (skipped without them) ----------------------------------------------------

EXPECTED_DROPS = {  # file: (rows read, {(reason, line)}), as found in the recordings
    "AX12A_NOLOAD_1": (207, {("backwards", 195), ("broken", 206)}),
    "AX12A_NOLOAD_2": (214, set()),
    "AX12A_NOLOAD_3": (224, set()),
    "AX12A_LOAD1_1": (178, set()),
    "AX12A_LOAD1_2": (197, {("broken", 198)}),
    "AX12A_LOAD1_3": (154, {("broken", 131)}),
}


@pytest.fixture(scope="module")
def realdata():
    from lab.gap.ax12a_step import NOLOAD, LOAD1, default_realdata

    folder = default_realdata()
    if not all((folder / f"{n}.csv").is_file() for n in NOLOAD + LOAD1):
        pytest.skip(f"the real AX-12A recordings are not at {folder} (not in the repository: no license; "
                    "set SCARAB_REALDATA to the folder holding ax12a-step/)")
    return folder


@pytest.mark.parametrize("name", sorted(EXPECTED_DROPS))
def test_the_real_recordings_every_quirk_counted(realdata, name):
    rec = read_wizard_csv(realdata / f"{name}.csv")
    rows, drops = EXPECTED_DROPS[name]
    assert rec.rows_read == rows
    assert {(d.reason, d.line) for d in rec.dropped} == drops
    assert len(rec.t) + len(rec.dropped) == rows
    assert np.all(np.diff(rec.t) > 0) and rec.t[-1] > 2.5
    assert 0.012 < np.median(np.diff(rec.t)) < 0.020  # ~60 Hz, irregular
    resp = rec.step()
    assert resp.settled == (498 if "NOLOAD" in name else 499)
    assert estimate_goal(rec.t, rec.ticks, resp).goal == resp.settled + 1  # came to rest from below


def test_the_real_recordings_import_as_one_log(realdata, tmp_path, scarab):
    files = [realdata / f"AX12A_NOLOAD_{i}.csv" for i in (1, 2, 3)]
    assert scarab("log", "import", "wizard", *files, "-o", tmp_path / "noload.csv") == 0
    log = read_log(tmp_path / "noload.csv")
    assert log.meta["runs"] == "3" and log.meta["broken_rows_dropped"] == "1" and log.meta["backwards_rows_dropped"] == "1"
    assert len(log.segment_bounds()) == 3
    assert log.meta["goal_ticks"] == "499;499;499"
