"""`scarab bench engines` (lab/bench/engines.py): the withheld suite under each physics engine.
Fast: the suite itself takes minutes per engine, so the comparison, the criteria and the table
are checked on made-up suite results and tiny logs; the interpreter probe and the CLI's bad
input are real."""
from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from hal.ax12 import RAD_PER_TICK
from lab.bench import engines
from lab.datasets import write_dataset
from lab.logio import JointLog


def _row(case, truth, top1, status, named, gap, shrink):
    return {"case": case, "effects": [], "truth": truth, "top1": top1,
            "top1_correct": bool(truth) and top1 in truth, "status": status, "named": named,
            "named_correct": sorted(named) == sorted(truth), "gap_before": gap, "shrink": shrink,
            "top1_shrink": shrink, "seconds": 1.0}


def _engine(label, rows, folder):
    return {"label": label, "python": sys.executable, "versions": {"mujoco": label.split("-")[1]}, "dir": str(folder),
            "started_utc": "2026-12-21T00:00:00+00:00", "wall_s": 100.0, "cpu_s": 90.0, "diagnosis_s": 12.0,
            "loadavg_before": [1.0, 1.0, 1.0], "loadavg_after": [2.0, 1.0, 1.0], "calibration": {},
            "summary": {"visible_top1_accuracy": 1.0, "visible_single_logs": 2, "pairs": 0, "pairs_named_exactly": 0,
                        "vanilla_status": "none", "gap": rows[1]["gap_before"]},
            "criteria": engines.criteria(rows), "cases": rows}


def _log(path, meas_ticks):
    n = len(meas_ticks)
    meas = np.zeros((n, 3))
    meas[:, 1] = np.asarray(meas_ticks) * RAD_PER_TICK
    write_dataset(path, JointLog({"period": "0.01", "source": "test"}, np.arange(n) * 0.01, None,
                                 ("coxa", "femur", "tibia"), np.zeros((n, 3)), meas))


def test_the_probe_names_this_interpreters_engine():
    info = engines.engine_info(sys.executable)
    assert info["mujoco"] == mujoco.__version__ and info["numpy"] == np.__version__


def test_an_interpreter_that_is_not_there_is_named():
    with pytest.raises(engines.EngineError, match="/nonexistent/python"):
        engines.engine_info("/nonexistent/python")


def test_a_folder_with_logs_is_refused(tmp_path):
    (tmp_path / "reference.csv").write_text("x")
    with pytest.raises(engines.EngineError, match="not empty"):
        engines.run_suite(sys.executable, tmp_path, tmp_path / "out.json", 1, 1, 0)


def test_criteria_are_issue_7s():
    good = [_row("vanilla", [], "backlash:femur", "none", [], 0.0002, 0.0),
            _row("gain#0", ["gain:tibia"], "gain:tibia", "named", ["gain:tibia"], 0.01, 0.96),
            _row("torque_limit#0", ["torque_limit:coxa"], "backlash:femur", "none", [], 0.0002, 0.0),
            _row("backlash#0", ["backlash:tibia"], "backlash:tibia", "named", ["backlash:tibia"], 0.01, 0.77)]
    assert engines.criteria(good)["pass"]
    # the loose tibia missed (MuJoCo 4.2's log of the suite's draw): the backlash test fails
    missed = dict(good[3], top1="payload:femur", top1_correct=False, status="none", named=[], top1_shrink=0.0)
    c = engines.criteria(good[:3] + [missed])
    assert c["backlash_right"] is False and c["shrink_when_right"] is True and c["pass"] is False
    assert engines.criteria(good[:3] + [dict(good[3], top1_shrink=0.63)])["backlash_right"] is False
    weak = [dict(good[1], top1_shrink=0.5)]
    assert engines.criteria(good[:1] + weak)["shrink_when_right"] is False
    wrong = [dict(good[1], top1="payload:femur", top1_correct=False)]
    c = engines.criteria(good[:1] + wrong)
    assert c["visible_top1"] is False and c["pass"] is False
    assert engines.criteria([dict(good[0], status="named", named=["gain:coxa"])] + good[1:])["vanilla_none"] is False


def test_the_comparison_counts_verdicts_and_ticks(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    for folder, ticks in ((a, [0, 1, 2, 3]), (b, [0, 1, 4, 3])):
        _log(folder / "gain_0-1007.csv", ticks)
        _log(folder / "reference.csv", [5, 5, 5, 5])
        _log(folder / "vanilla-1000.csv", [0, 0, 0, 0])
    rows_a = [_row("vanilla", [], "backlash:femur", "none", [], 0.0002, 0.0),
              _row("gain#0", ["gain:tibia"], "gain:tibia", "named", ["gain:tibia"], 0.01063, 0.96)]
    rows_b = [rows_a[0], _row("gain#0", ["gain:tibia"], "payload:femur", "named", ["payload:femur"], 0.00997, 0.0)]
    result = {"schema": engines.SCHEMA, "suite": {"seed": 1, "draws": 1, "pairs": 0, "command": "-"},
              "machine": {"cpus": 2, "cpu": "test CPU"},
              "engines": [_engine("mujoco-3.17.0", rows_a, a), _engine("mujoco-4.2.0", rows_b, b)]}
    result["comparison"] = cmp = engines.compare(result["engines"])
    assert (cmp["same_verdict"], cmp["same_top1"], cmp["of"]) == (1, 1, 2)
    assert cmp["summary_keys_differing"] == ["gap"]
    gain = cmp["cases"][1]
    assert gain["same_verdict"] is False
    d = gain["logs"]["mujoco-4.2.0"]
    assert (d["meas_max_abs_ticks"], d["meas_samples_differing"], d["first_difference_s"]) == (2, 1 / 12, 0.02)
    assert d["set_max_abs_rad"] == 0.0
    assert cmp["cases"][0]["logs"]["mujoco-4.2.0"]["first_difference_s"] is None
    assert cmp["reference_log"]["mujoco-4.2.0"]["meas_max_abs_ticks"] == 0
    table = engines.markdown_table(result)
    assert "| gain#0 | gain:tibia | 10.63 / 9.97 | named: gain:tibia | named: payload:femur | 96 % / 0 % | **no** | 2, 8.3 % |" in table
    assert "Same verdict in 1 of 2 cases" in table
    assert engines.criteria(rows_b)["pass"] is False and "FAIL: visible_top1, shrink_when_right, backlash_right" in table

    # the CLI prints the same table from the JSON, without running anything
    path = tmp_path / "engines.json"
    path.write_text(json.dumps(result))
    p = subprocess.run([sys.executable, "-m", "lab.cli.toolbox", "bench", "engines", "--from-json", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout == table


@pytest.mark.parametrize("args, says", [
    (["--python", "/nonexistent/python"], "/nonexistent/python"),
    (["--draws", "0"], "--draws must be in [1, 5], got 0"),
    (["--from-json", "MISSING"], "--from-json MISSING"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    out = tmp_path / "out.json"
    args = [a.replace("MISSING", str(tmp_path / "missing.json")) for a in args]
    says = says.replace("MISSING", str(tmp_path / "missing.json"))
    p = subprocess.run([sys.executable, "-m", "lab.cli.toolbox", "bench", "engines", *args, "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1 and says in p.stderr, p.stderr
    assert not out.exists() and not list(tmp_path.iterdir())
