"""`scarab experiment contact-benchmark`: its scoring, the must-show verdict, the report, the CLI."""
import json

import numpy as np
import pytest

from lab.experiments import cb_metrics, cb_report
from lab.experiments.cb_metrics import Scored, summarize, trial_outcome
from lab.experiments.cb_walk import SpikedEstimator, Spikes, commanded_push
from lab.experiments.contact_benchmark import SCHEMA, must_show, sudden_change
from lab.touchdowns import SwingOutcome
from gait.kinematics import robot_kinematics
from gait.robot import load_robot


def swing(kind, latency=None, push=None, index=None, past_nominal=False):
    return Scored(SwingOutcome(0, "contact", 10, latency, kind), push, index, past_nominal)


# --- scoring ------------------------------------------------------------------------------------------


def test_a_trial_is_one_swing_decided_by_its_first_flag():
    truth = np.zeros(30, dtype=bool)
    truth[12:20] = True
    flag = np.zeros(30, dtype=bool)
    flag[14:] = True
    assert (trial_outcome(flag, truth).kind, trial_outcome(flag, truth).latency) == ("detected", 2)
    early = flag.copy()
    early[5] = True  # the leg would have stopped at row 5, before the obstacle
    assert trial_outcome(early, truth).kind == "premature"
    late = np.zeros(30, dtype=bool)
    late[16] = True
    assert trial_outcome(late, truth).kind == "late"
    assert trial_outcome(np.zeros(30, bool), truth).kind == "missed"
    assert trial_outcome(np.zeros(30, bool), np.zeros(30, bool)).kind == "no_ground"
    assert trial_outcome(flag, np.zeros(30, bool)).kind == "premature"  # T1: any stop is premature


def test_summary_counts_what_a_user_reads():
    swings = ([swing("detected", 1, 0.0015)] * 90 + [swing("detected", 3, 0.0055)] * 5
              + [swing("late", 6, 0.009)] * 3 + [swing("missed")] * 2 + [swing("premature")] * 4)
    m = summarize(swings)
    assert m["swings"] == 104 and m["touchdowns"] == 100
    assert m["recall"] == pytest.approx(0.95)
    assert m["premature_per_100_swings"] == pytest.approx(100 * 4 / 104)
    assert m["latency_ticks"]["median"] == 1 and m["latency_ticks"]["max"] == 6
    assert m["latency_ticks"]["p90"] == pytest.approx(np.percentile([1] * 90 + [3] * 5 + [6] * 3, 90))
    assert m["late_5mm"] == 8 and m["late_5mm_per_100_touchdowns"] == pytest.approx(8.0)
    assert len(m["latencies"]) == 98
    empty = summarize([])
    assert empty["recall"] is None and empty["latency_ticks"]["median"] is None


def test_the_first_swings_after_a_change_and_descents_into_holes_are_counted_apart():
    swings = ([swing("premature", index=1), swing("late", 4, index=2, past_nominal=True)]
              + [swing("detected", 1, index=i) for i in range(3, 9)] + [swing("premature", index=9, past_nominal=True)])
    m = summarize(swings)
    assert m["past_nominal"] == {"swings": 2, "premature": 1}
    parts = cb_metrics.by_swing_after_change(swings)
    assert parts["first_swings"] == cb_metrics.FIRST_SWINGS == 5
    first, later = parts["first"], parts["later"]
    assert (first["swings"], first["premature"], first["late"], first["detected"]) == (5, 1, 1, 3)
    assert (later["swings"], later["premature"], later["detected"]) == (4, 1, 3)
    assert later["latency_ticks"]["median"] == 1


class _Recorder:
    name = "recorder"

    def __init__(self):
        self.seen = []

    def start_swing(self, leg, measured, goal):
        pass

    def update(self, leg, goal, measured, checking):
        self.seen.append(np.array(measured, dtype=float))
        return None


def test_spikes_are_one_tick_whole_ticks_on_one_joint_of_what_the_estimator_is_fed():
    from hal.ax12 import RAD_PER_TICK

    inner = _Recorder()
    spiked = SpikedEstimator(inner, Spikes(rate=0.2, lo=2, hi=40, seed=3))
    q = np.array([0.1, 0.2, 0.3])
    fed = [q.copy() for _ in range(2000)]
    for k, m in enumerate(fed):
        spiked.update(0, q, m, checking=k % 2 == 0)
    assert all(np.array_equal(m, q) for m in fed)  # the caller's reading is untouched
    off = [(s - q) / RAD_PER_TICK for s in inner.seen]
    hit = [o for o in off if np.abs(o).max() > 1e-9]
    assert len(hit) == spiked.injected and 300 < spiked.injected < 500  # rate 0.2 of 2000
    assert 0 < spiked.during_descent < spiked.injected
    for o in hit:
        assert np.count_nonzero(np.abs(o) > 1e-9) == 1  # one joint
        v = np.abs(o).max()
        assert abs(v - round(v)) < 1e-6 and 2 <= round(v) <= 40  # whole AX-12 ticks in [lo, hi]
    again = _Recorder()
    SpikedEstimator(again, Spikes(rate=0.2, lo=2, hi=40, seed=3)).update(0, q, q, True)
    assert np.array_equal(again.seen[0], inner.seen[0])  # reproducible from the seed


def test_commanded_push_is_the_foot_travel_after_the_contact_began():
    kin = robot_kinematics(load_robot())[0]
    feet = [np.array([0.12, 0.0, -0.05 - 0.0015 * k]) for k in range(20)]  # 1.5 mm down per tick
    goals = np.array([kin.ik_nearest(p) for p in feet])
    # contact observable at tick 8 (began in tick 7), detected at tick 12: goals 7..11 were sent
    assert commanded_push(goals, kin, 8, 12) == pytest.approx(4 * 0.0015, abs=1e-5)
    assert commanded_push(goals, kin, 8, 8) == pytest.approx(0.0, abs=1e-9)  # seen at once: nothing pushed


def _row(scenario, kind, variant, recall, premature, median):
    return {"scenario": scenario, "estimator": kind, "variant": variant, "status": "ok", "recall": recall,
            "premature_per_100_swings": premature, "latency_ticks": {"median": median, "p90": median, "max": median},
            "fell": False}


def test_must_show_holds_only_when_ours_passes_every_modification_and_linear_none():
    rows = [_row("mod:a", "oe", "vanilla", 1.0, 0.0, 2), _row("mod:b", "oe", "vanilla", 0.995, 0.5, 2),
            _row("mod:a", "linear", "vanilla", 0.6, 30, 4), _row("mod:b", "linear", "vanilla", 0.5, 40, 3),
            _row("rough", "oe", "vanilla", 0.2, 90, 9)]  # not a modification: not in the table
    doc = {"results": rows}
    ms = must_show(doc)
    assert ms["holds"] is True and len(ms["rows"]) == 4
    rows[1]["premature_per_100_swings"] = 1.5  # one modification over the limit
    assert must_show(doc)["holds"] is False
    rows[1]["premature_per_100_swings"] = 0.5
    rows[3].update(recall=1.0, premature_per_100_swings=0.0, latency_ticks={"median": 1})  # linear passes one
    assert must_show(doc)["holds"] is False
    assert must_show({"results": rows[:2]})["holds"] is None  # no linear: not judged
    assert cb_metrics.meets_must_show(rows[0]) == {"recall": True, "premature": True, "median_latency": True, "all": True}
    # the variants after a change are judged apart, never in this claim
    assert len(must_show({"results": rows + [_row("mod:a", "oe", "changed", 0.5, 9, 4)]})["rows"]) == 4


def _changed_row(scenario, variant, recall, premature, median, first_premature=0):
    r = _row(scenario, "oe", variant, recall, premature, median)
    part = {"swings": 30, "recall": 1.0, "premature": first_premature, "premature_per_100_swings": first_premature / 0.3,
            "latency_ticks": {"median": median}}
    r.update(swings=100, premature=round(premature), past_nominal={"swings": 12, "premature": 0},
             after_change={"first_swings": 5, "first": part, "later": {**part, "swings": 70, "premature": 0,
                                                                        "premature_per_100_swings": 0.0}})
    if variant == "spikes":
        r["spikes"] = {"rate_per_leg_tick": 0.02, "ticks": [2, 40], "injected": 250, "during_descent": 120}
    return r


def test_the_sudden_change_verdict_needs_every_modification_with_and_without_spikes():
    rows = [_changed_row("mod:a", "changed", 1.0, 0.0, 1), _changed_row("mod:a", "spikes", 0.995, 1.0, 2),
            _changed_row("mod:b", "changed", 0.99, 0.5, 2)]
    sc = sudden_change({"results": rows})
    assert sc["holds"] is True and len(sc["rows"]) == 3
    assert sc["rows"][0]["first"]["swings"] == 30 and sc["rows"][0]["later"]["premature"] == 0
    assert sc["rows"][1]["spikes"]["during_descent"] == 120 and sc["rows"][0]["past_nominal"]["swings"] == 12
    rows[1]["premature_per_100_swings"] = 3.0  # spikes stop legs early
    sc = sudden_change({"results": rows})
    assert sc["holds"] is False and sc["fails_on"] == ["a (spikes)"] and "a (changed)" in sc["holds_on"]
    assert sudden_change({"results": []})["holds"] is None


def _synthetic_doc():
    res = []
    for sid in ("trials", "rough", "mod:weight(t)"):
        for kind in ("linear", "oe"):
            r = {**_row(sid, kind, "vanilla", 0.99, 0.5, 2), **summarize([swing("detected", 2, 0.003)] * 10),
                 "free_run_crmse": 0.01, "fell": False}
            if sid == "trials":
                r["trials"] = {"T1": {"kind": "premature", "latency": None, "first_flag_row": 20},
                               "T4": {"kind": "detected", "latency": 1, "first_flag_row": 51}}
            res.append(r)
        if sid.startswith("mod:"):
            res.append({"scenario": sid, "estimator": "linear", "variant": "adapted", "status": "n/a"})
            res.append({**res[-2], "variant": "adapted"})
            for variant in ("changed", "spikes"):
                res.append({**res[-1], **summarize([swing("detected", 2, 0.003)] * 10), **_changed_row(sid, variant, 0.99, 0.5, 2),
                            "variant": variant})
    est = {k: {"label": k, "adapts": k == "oe", "trained_on": "vanilla", "model_file": "m", "from_cache": True,
               "prediction_us_per_leg": {"mean": 20.0, "median_of_walks": 19.0, "walks": 2, "calls": 100}}
           for k in ("linear", "oe")}
    doc = {"schema": SCHEMA, "quick": True, "created_utc": "2026-01-01T00:00:00Z", "wall_seconds": 1.0,
           "machine": {"cpus": 2, "load_avg_start": [1.0, 1.0, 1.0], "load_avg_end": [1.0, 1.0, 1.0]},
           "config": {"walk_distance_m": 1.0, "first_swings_after_change": 5, "spike_rate_per_leg_tick": 0.02,
                      "spike_ticks": [2, 40]}, "estimators": est, "results": res,
           "scenarios": [{"id": "trials", "group": "trials", "seeds": []},
                         {"id": "rough", "group": "terrain", "seeds": [1]},
                         {"id": "mod:weight(t)", "group": "modification", "seeds": [1]}]}
    doc["must_show"] = must_show(doc)
    return doc


def test_report_shows_the_must_show_table_and_embeds_its_figures(tmp_path):
    doc = _synthetic_doc()
    figs = cb_report.figures(doc)
    assert set(figs) == set(cb_report.FIGURES) and all(f.startswith(b"\x89PNG") for f in figs.values())
    md = cb_report.render(doc, str(tmp_path / "fig"), str(tmp_path / "r.md"), "scarab experiment contact-benchmark")
    assert "## The claim: every leg modification, trained on the unmodified leg only" in md
    assert "| weight(t) | oe, adapted |" in md and "| weight(t) | linear |" in md
    assert "n/a (no online adaptation)" in md
    assert "## After a sudden change, and with reading spikes" in md
    assert "| weight(t) | oe, after a change |" in md and "| weight(t) | oe, after a change, spikes |" in md
    assert "120 in descents (250 in all)" in md and "0 of 12" in md
    assert "![contact-benchmark-recall](fig/contact-benchmark-recall.png)" in md


# --- the command line -------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["--estimators", "bogus"], "unknown estimator kind 'bogus'"),
    (["--profile", "tiny"], "--profile does not apply"),
    (["--estimators", ","], "no estimator named"),
])
def test_bad_input_is_one_line_and_exit_2_with_no_output(tmp_path, argv, message, scarab, error_line):
    out = tmp_path / "cb.json"
    assert scarab("experiment", "contact-benchmark", "--json", out, *argv) == 2
    assert message in error_line()
    assert not out.exists()


def test_missing_output_directory_and_options_of_other_experiments_are_refused(tmp_path, scarab, error_line):
    assert scarab("experiment", "contact-benchmark", "--json", tmp_path / "no" / "cb.json") == 2
    assert "does not exist" in error_line()
    assert scarab("experiment", "contact-benchmark") == 2
    assert "nothing to write" in error_line()
    assert scarab("experiment", "history", "--quick", "--json", tmp_path / "h.json") == 2
    assert "contact-benchmark only" in error_line()
    assert scarab("experiment", "bogus", "--json", tmp_path / "b.json") == 2
    assert "unknown experiment 'bogus'" in (line := error_line()) and "contact-benchmark" in line


@pytest.mark.slow
def test_quick_benchmark_end_to_end(tmp_path, capsys, scarab):
    """The --quick subset (about a minute): every scenario scored for every estimator, outputs written."""
    out, plots = tmp_path / "cb.json", tmp_path / "fig"
    assert scarab("experiment", "contact-benchmark", "--quick", "--estimators", "threshold", "linear", "oe",
                  "--cache", tmp_path / "cache", "--json", out, "--plots", plots) == 0
    doc = json.loads(out.read_text())
    assert doc["schema"] == SCHEMA and doc["quick"] is True
    ids = [s["id"] for s in doc["scenarios"]]
    assert ids == ["trials", "rough", "mod:weight(t)"]
    got = {(r["scenario"], r["estimator"], r["variant"]): r for r in doc["results"]}
    for sid in ids:
        for kind in ("threshold", "linear", "oe"):
            r = got[(sid, kind, "vanilla")]
            assert r["status"] == "ok" and r["swings"] > 0
            assert r["free_run_crmse"] > 0
    assert got[("mod:weight(t)", "linear", "adapted")]["status"] == "n/a"
    adapted = got[("mod:weight(t)", "oe", "adapted")]
    assert adapted["status"] == "ok" and adapted["warmup"]["distance_m"] > 0
    for variant in ("changed", "spikes"):  # scored from the first swing after the change
        r = got[("mod:weight(t)", "oe", variant)]
        assert r["status"] == "ok" and r["after_change"]["first"]["swings"] > 0 and r["warmup"]["effects"] == []
        assert set(r["past_nominal"]) == {"swings", "premature"}
    assert got[("mod:weight(t)", "oe", "spikes")]["spikes"]["injected"] > 0
    assert ("mod:weight(t)", "linear", "changed") not in got
    assert {row["variant"] for row in doc["must_show"]["sudden_change"]["rows"]} == {"changed", "spikes"}
    assert got[("rough", "oe", "vanilla")]["touchdowns"] >= 20
    assert set(got[("trials", "oe", "vanilla")]["trials"]) == {"T1", "T4"}
    assert {r["estimator"] for r in doc["must_show"]["rows"]} == {"oe", "linear"}
    for kind, e in doc["estimators"].items():
        assert e["prediction_us_per_leg"]["calls"] > 0 and e["prediction_us_per_leg"]["mean"] > 0
    report = (plots / "contact-benchmark.md").read_text()
    assert "## The claim: every leg modification, trained on the unmodified leg only" in report
    for stem in cb_report.FIGURES:
        assert (plots / f"{stem}.png").read_bytes().startswith(b"\x89PNG")
        assert f"({stem}.png)" in report
    assert "must-show" in capsys.readouterr().out
