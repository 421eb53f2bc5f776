"""`scarab bench loop --from-json`: the README's table, made from a run's JSON, never typed."""
from __future__ import annotations

import json

from lab.bench.loop import markdown_table, summarize, verdict


def _run(p99: float, floor_p99: float, overruns: int) -> dict:
    dist = {"p50": 5.0, "p99": p99, "p999": p99, "max": p99}
    return {"fifo": True, "load": "one busy process", "emulator": "own", "ticks": 6000, "overruns": overruns,
            "jitter_us": dist, "control_cpu_us": {"p50": 200.0, "p99": 450.0, "p999": 600.0, "max": 800.0},
            "host_floor": {"jitter_us": {"p50": 2.0, "p99": floor_p99, "max": floor_p99}, "missed_deadline_rate": 0.0},
            "estimator_fallbacks": {}}


def _result(runs) -> dict:
    summary = summarize(runs)
    return {"schema": "scarab-bench-loop/2", "pairs": len(runs), "seconds_per_run": 60.0,
            "host_floor_seconds_per_run": 20.0, "machine": {"cpus": 2, "cpu": "test"},
            "load_before": [1.0, 1.0, 1.0], "load_after": [2.0, 2.0, 2.0], "summary": summary, "verdict": verdict(summary)}


def test_the_table_shows_each_configuration_against_its_floor_and_the_verdict():
    table = markdown_table(_result([_run(20, 10, 0), _run(30, 12, 1), _run(900, 5, 0)]))
    row = next(line for line in table.splitlines() if line.startswith("| fifo on load"))
    assert "| 3 | 30 us | 10 us | +18 us |" in row and row.endswith("| 0 | pass |")
    failing = markdown_table(_result([_run(500, 10, 0), _run(400, 12, 0), _run(20, 5, 0)]))
    assert "FAIL" in failing and "load average 1.0/1.0/1.0 → 2.0/2.0/2.0" in failing


def test_from_json_prints_the_table_and_refuses_what_is_not_a_result(tmp_path, scarab, capsys, error_line):
    """`scarab bench loop --from-json` in-process (its main, as the entry point runs it)."""
    good = tmp_path / "loop.json"
    good.write_text(json.dumps(_result([_run(20, 10, 0)] * 3)))
    status = scarab("bench", "loop", "--from-json", good)
    out = capsys.readouterr()
    assert status == 0 and out.out.startswith("| configuration |"), out.err
    for bad in ('{"schema": "scarab-walk/1"}', "[1", ""):
        path = tmp_path / "bad.json"
        path.write_text(bad)
        assert scarab("bench", "loop", "--from-json", path) == 2, bad
        assert "not a bench loop result" in error_line(), bad  # one line, no traceback
