"""docs/gap.md's withheld table comes from a result file by one command: every row and every
summary number from the result, the rest of the page untouched, a file that is not a result
refused in one line."""
from __future__ import annotations

import json

from lab.gap.withheld_report import BEGIN, END, main, render


def _row(case, effects, truth, top1, correct, named, status, gap, shrink, top_shrink):
    return {"case": case, "effects": effects, "truth": truth, "top1": top1, "top1_correct": correct,
            "named": named, "named_params": [], "status": status, "named_correct": sorted(named) == sorted(truth),
            "gap_before": gap, "shrink": shrink, "top1_shrink": top_shrink, "top1_shrink_above_floor": None,
            "seconds": 1.0}


def _doc():
    rows = [_row("vanilla", [], [], "backlash:femur", False, [], "none", 0.00023, None, 0.4),
            _row("spring#0", ["spring:coxa:0.39,-1.18"], ["spring:coxa"], "spring:coxa", True, ["spring:coxa"],
                 "named", 0.0271, 0.98, 0.98),
            _row("torque_limit#0", ["torque_limit:coxa:0.29"], ["torque_limit:coxa"], "backlash:femur", False, [],
                 "none", 0.00021, None, 0.55),
            _row("pair#0", ["gain:tibia:0.5", "delay:all:0.02"], ["gain:tibia", "delay:all"], "delay:all", True,
                 ["delay:all"], "named", 0.009, 0.8, 0.8)]
    summary = {"visible_single_logs": 1, "visible_top1_accuracy": 1.0, "pairs": 1, "pairs_top1_in_truth": 1,
               "pairs_named_exactly": 0, "single_logs": 2, "top1_correct": 1, "top1_accuracy": 0.5,
               "shrink_when_correct_min": 0.98, "shrink_when_correct_median": 0.98,
               "shrink_above_floor_when_correct_min": None, "vanilla_status": "none"}
    return {"schema": "scarab-gap-withheld/1", "seed": 5, "draws": 1, "pairs": 1, "min_gap": 0.00077,
            "calibration": {"reference_gap": {"total": 0.000155}}, "rows": rows, "summary": summary,
            "run": {"started_utc": "2026-12-21 05:23", "seconds": 600.0, "loadavg_start": 2.0, "loadavg_end": 3.0}}


def test_every_row_and_summary_number_comes_from_the_result():
    block = render(_doc())
    assert block.startswith(BEGIN) and block.endswith(END)
    assert "| spring#0 | spring:coxa:0.39,-1.18 | 27.10 | spring:coxa (98 %) ✓ | named: spring:coxa | 98 % |" in block
    assert "| torque_limit#0 | torque_limit:coxa:0.29 | 0.21 | backlash:femur (55 %) ✗ | none: — | 0 % |" in block
    assert "top-1 effect and site: 1 of 2 (50 %)" in block and "threshold (0.77 mrad): 100 %" in block
    assert "Missed: torque_limit#0 (none, gap 0.21 mrad)" in block
    assert "0 of 1 named exactly" in block and "`none`" in block and "0.155 mrad" in block
    assert "2026-12-21 05:23 UTC, 10 min wall" in block


def test_the_command_rewrites_only_its_block_and_refuses_what_is_not_a_result(tmp_path, capsys):
    result, page = tmp_path / "w.json", tmp_path / "gap.md"
    result.write_text(json.dumps(_doc()))
    page.write_text(f"# Gap\n\nbefore\n\n{BEGIN}\nold table\n{END}\n\nafter\n")
    assert main([str(result), "--doc", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# Gap\n\nbefore\n\n") and text.endswith("\n\nafter\n") and "old table" not in text
    assert text.count(BEGIN) == 1 and "| spring#0 |" in text
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "scarab-detect/1"}))
    assert main([str(other), "--doc", str(page)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a scarab-gap-withheld/1 result" in err[0]
    assert page.read_text() == text  # nothing written on a refusal


def test_a_pair_whose_gap_is_under_the_threshold_is_counted_apart():
    """A pair the log cannot show (its gap under the "something to explain" threshold) is one
    no verdict can name: the summary counts the visible pairs apart, and the page says both."""
    from lab.gap.withheld import summarize

    doc = _doc()
    doc["rows"].append(_row("pair#1", ["torque_limit:femur:0.37", "payload:femur:-0.015,0.02"],
                            ["torque_limit:femur", "payload:femur"], "payload:femur", True, [], "none", 0.0004,
                            0.0, 0.02))
    doc["rows"].append(_row("pair#2", ["spring:coxa:0.3,0.5", "gain:tibia:0.5"], ["spring:coxa", "gain:tibia"],
                            "spring:coxa", True, ["spring:coxa", "gain:tibia"], "named", 0.02, 0.9, 0.7))
    s = summarize(doc["rows"], min_gap=doc["min_gap"])
    assert (s["pairs"], s["pairs_named_exactly"], s["visible_pairs"], s["visible_pairs_named_exactly"]) == (3, 1, 2, 1)
    doc["summary"] = s
    assert "1 of 3 named exactly (1 of the 2 above the threshold)" in render(doc)
