"""`scarab bench loop`: each run is judged against the host's floor measured beside it, the
verdict on medians over the runs, and the bench runs (floor, daemon, floor, ...)."""
import json
import subprocess
import sys

import pytest

from lab.bench.loop import MIN_PAIRS, TARGETS, adjacent_floor, summarize, verdict


def _floor(p99, missed=0, ticks=1000):
    return {"ticks": ticks, "missed_deadlines": missed, "jitter_us": {"p50": 5.0, "p99": p99, "max": 3 * p99}}


def _run(fifo, load, p99, overruns, floor_p99, floor_missed=0, ticks=6000, fallbacks=None):
    return {"fifo": fifo, "load": "one busy process" if load else "idle", "ticks": ticks,
            "jitter_us": {"p50": 10.0, "p99": p99, "p999": p99 * 2, "max": p99 * 3},
            "overruns": overruns, "control_cpu_us": {"p50": 200.0, "p99": 400.0, "p999": 500.0, "max": 900.0},
            "host_floor": adjacent_floor(_floor(floor_p99, floor_missed), _floor(floor_p99, floor_missed)),
            "estimator_fallbacks": fallbacks or {}}


def test_a_run_is_judged_against_the_mean_of_the_floors_before_and_after_it():
    f = adjacent_floor(_floor(100.0, missed=2), _floor(300.0, missed=0))
    assert f["jitter_us"]["p99"] == 200.0 and f["missed_deadline_rate"] == pytest.approx(0.001)
    assert adjacent_floor({"error": "refused"}, _floor(50.0))["jitter_us"]["p99"] == 50.0
    assert "error" in adjacent_floor({"error": "a"}, {"error": "b"})


def test_a_slow_host_does_not_fail_a_daemon_that_stays_within_100_us_of_it():
    # the host's floor is 2 ms at p99 here: an absolute 200 us target would fail any daemon
    runs = [_run(True, True, 2050.0 + d, 3, 2000.0, floor_missed=1) for d in (0.0, 40.0, 80.0)]
    s = summarize(runs)["fifo_on_load"]
    assert s["runs"] == MIN_PAIRS and s["median"]["jitter_over_floor_us"]["p99"] == pytest.approx(90.0)
    assert verdict(summarize(runs))["fifo_on_load"] == {"jitter_over_floor_ok": True, "overruns_ok": True,
                                                         "no_budget_fallbacks": True, "provisional": False}


def test_jitter_or_overruns_beyond_the_floor_fail_and_one_disturbed_run_does_not_decide():
    over = TARGETS["jitter_over_floor_p99_us"]
    calm = [_run(True, False, 100.0 + 2 * over, 0, 100.0) for _ in range(3)]
    assert verdict(summarize(calm))["fifo_on_idle"]["jitter_over_floor_ok"] is False
    overrunning = [_run(True, False, 120.0, 60, 100.0, floor_missed=0) for _ in range(3)]  # 1 % vs 0 %
    assert verdict(summarize(overrunning))["fifo_on_idle"]["overruns_ok"] is False
    one_bad = [_run(True, False, 120.0, 0, 100.0), _run(True, False, 5000.0, 40, 100.0), _run(True, False, 130.0, 0, 100.0)]
    s = summarize(one_bad)["fifo_on_idle"]
    assert verdict(summarize(one_bad))["fifo_on_idle"]["jitter_over_floor_ok"] is True
    assert s["worst"]["jitter_over_floor_p99_us"] == 4900.0  # reported, not hidden


def test_budget_fallbacks_fail_the_verdict_and_too_few_runs_are_provisional():
    runs = [_run(True, True, 110.0, 0, 100.0, fallbacks={"budget": ["LF", "RM"]})]
    s = summarize(runs)["fifo_on_load"]
    assert s["estimator_fallbacks"] == {"budget": 2}
    v = verdict(summarize(runs))["fifo_on_load"]
    assert v["no_budget_fallbacks"] is False and v["provisional"] is True
    assert set(verdict(summarize([_run(False, False, 90.0, 0, 80.0)]))) == set()  # FIFO runs only


@pytest.mark.slow
def test_the_bench_interleaves_floors_and_daemon_runs_and_writes_its_json(tmp_path):
    out = tmp_path / "loop.json"
    r = subprocess.run([sys.executable, "-m", "lab.cli.toolbox", "bench", "loop", "--seconds", "5", "--pairs", "2",
                        "--floor-seconds", "1", "--config", "fifo_on_load", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["schema"] == "scarab-bench-loop/2" and result["pairs"] == 2 and len(result["runs"]) == 2
    first, second = result["runs"]
    assert first["floor_after"] == second["floor_before"]  # floor, run, floor, run, floor
    for run in result["runs"]:
        assert run["exit_code"] == 0 and run["ticks"] >= 100  # up to 500; fewer on a loaded machine (skipped)
        assert run["robot_state_at_end"] == "walking" and run["load"] == "one busy process"
        assert run["floor_before"]["jitter_us"]["n"] >= 50 and run["floor_after"]["jitter_us"]["n"] >= 50
        assert run["host_floor"]["windows"] == 2
    (key,) = result["summary"]  # fifo_on_load, or fifo_off_load where SCHED_FIFO is refused
    assert key in ("fifo_on_load", "fifo_off_load")
    assert result["summary"][key]["median"]["jitter_over_floor_us"]["p99"] is not None
    assert "over its adjacent floors" in r.stdout
