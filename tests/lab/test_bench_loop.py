"""`scarab bench loop`: the verdict is taken on medians over repeated runs, and the bench runs."""
import json
import subprocess
import sys

import pytest

from lab.bench.loop import TARGETS, summarize, verdict


def _run(fifo, load, p99, overruns, cpu_max):
    return {"fifo": fifo, "load": "one busy process" if load else "idle",
            "jitter_us": {"p50": 10.0, "p99": p99, "p999": p99 * 2, "max": p99 * 3},
            "overruns": overruns, "control_cpu_us": {"p50": 200.0, "p99": 400.0, "p999": 500.0, "max": cpu_max}}


def test_one_disturbed_run_does_not_decide_the_verdict_but_is_reported_as_the_worst():
    runs = [_run(True, True, 90.0, 0, 700.0), _run(True, True, 2500.0, 4, 3000.0), _run(True, True, 110.0, 0, 800.0),
            _run(False, False, 900.0, 1, 700.0)]
    s = summarize(runs)
    assert s["fifo_on_load"]["runs"] == 3 and s["fifo_off_idle"]["runs"] == 1
    assert s["fifo_on_load"]["median"]["jitter_us"]["p99"] == 110.0
    assert s["fifo_on_load"]["worst"] == {"jitter_p99_us": 2500.0, "overruns": 4, "control_cpu_max_us": 3000.0}
    v = verdict(s)
    assert set(v) == {"fifo_on_load"}  # the targets are for SCHED_FIFO runs
    assert v["fifo_on_load"] == {"jitter_p99_ok": True, "overruns_ok": True, "controller_cpu_ok": True,
                                 "host_floor_jitter_p99_ok": None}  # no floor measured in these runs


def test_medians_beyond_the_targets_fail_the_verdict():
    over = TARGETS["fifo_jitter_p99_us"] * 2
    v = verdict(summarize([_run(True, False, over, 3, 1500.0)]))["fifo_on_idle"]
    assert v == {"jitter_p99_ok": False, "overruns_ok": False, "controller_cpu_ok": False,
                 "host_floor_jitter_p99_ok": None}


def test_the_host_floor_is_reported_beside_each_configuration():
    runs = [{**_run(True, True, p99, 0, 700.0), "host_floor": {"jitter_us": {"p50": 2.0, "p99": floor, "max": 900.0}}}
            for p99, floor in ((300.0, 250.0), (320.0, 200.0), (500.0, 260.0))]
    s = summarize(runs)["fifo_on_load"]["median"]
    assert s["host_floor_jitter_us"]["p99"] == 250.0
    assert s["jitter_over_floor_us"]["p99"] == 120.0  # median of 50, 120, 240 (per run, not of medians)
    v = verdict(summarize(runs))["fifo_on_load"]
    assert v["host_floor_jitter_p99_ok"] is False and v["jitter_p99_ok"] is False


@pytest.mark.slow
def test_the_bench_runs_and_writes_its_json(tmp_path):
    out = tmp_path / "loop.json"
    r = subprocess.run([sys.executable, "-m", "lab.cli.toolbox", "bench", "loop", "--seconds", "5",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["schema"] == "scarab-bench-loop/1" and len(result["runs"]) == 4
    for run in result["runs"]:
        assert run["exit_code"] == 0 and run["ticks"] >= 100  # up to 500; fewer on a loaded machine (skipped)
        assert run["robot_state_at_end"] == "walking"
        assert run["host_floor"]["jitter_us"]["n"] >= 100  # the bare sleeper ran before it
    assert set(result["summary"]) == {"fifo_off_idle", "fifo_off_load", "fifo_on_idle", "fifo_on_load"} or \
        set(result["summary"]) == {"fifo_off_idle", "fifo_off_load"}  # where SCHED_FIFO is refused
