"""`scarab bench view`: the verdict over runs without and with a live view attached."""
from __future__ import annotations

import pytest

from lab.bench.view import verdict


def _run(attached: bool, overruns: int, delivered: float | None = None, ticks: int = 2000) -> dict:
    run = {"view_attached": attached, "overruns": overruns, "ticks": ticks}
    if attached:
        run["view"] = {"delivered_fraction": delivered}
    return run


def test_the_view_passes_when_it_delivers_and_adds_no_overruns_beyond_the_allowance():
    v = verdict([_run(False, 1), _run(True, 3, 0.99), _run(True, 2, 1.0), _run(False, 0)])
    assert v["ok"] and v["delivered_fraction_min"] == 0.99
    assert v["overrun_rate_with"] == pytest.approx(2.5 / 2000) and v["overrun_rate_without"] == pytest.approx(0.5 / 2000)


def test_one_slow_spell_in_one_run_does_not_decide_the_verdict():
    runs = [_run(False, 0), _run(True, 0, 1.0), _run(True, 0, 1.0), _run(False, 0), _run(False, 0), _run(True, 13, 1.0)]
    assert verdict(runs)["ok"]
    runs[1] = _run(True, 13, 1.0)  # two of three runs with the view overrun: that is the view
    assert not verdict(runs)["overruns_ok"]


def test_a_view_that_drops_ticks_or_costs_the_loop_fails():
    assert not verdict([_run(False, 0), _run(True, 0, 0.94)])["delivered_ok"]
    assert not verdict([_run(False, 0), _run(True, 0, None)])["ok"]  # nothing reached the client
    costly = verdict([_run(False, 0), _run(True, 5, 1.0)])  # 0.25 % of the ticks more than without
    assert costly["delivered_ok"] and not costly["overruns_ok"] and not costly["ok"]


def test_without_attached_runs_there_is_no_verdict_to_pass():
    assert not verdict([_run(False, 0)])["ok"]
