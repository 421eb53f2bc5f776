"""`scarab realities detect` (lab/experiments/continuous_trials.py) end to end on one reality,
small: a short free log, the free circle and one foot plate."""
from __future__ import annotations

import json

import pytest

from lab.cli.toolbox import main
from lab.datasets import DatasetSpec
from lab.experiments import continuous_trials as ct
from lab.realities.families import draw

SMALL_FREE = DatasetSpec("free-3mm-small", targets=150, interp="3mm", seed=1)
SMALL_TRIALS = tuple(t for t in ct.TRIALS if t.name in ("T1", "T3"))


def test_one_reality_end_to_end(tmp_path):
    doc = ct.run([draw("seed-servo", 0)], tmp_path, include_ours=False, trials=SMALL_TRIALS, free=SMALL_FREE)
    assert doc["schema"] == ct.SCHEMA and doc["complete"]
    (fam,) = doc["realities"]
    assert fam["reality"]["name"] == "seed-servo#0"
    rows = {r["trial"]: r for r in fam["trials"]}
    assert rows["T1"]["episodes"] == 0 and rows["T1"]["free_flagged"] == 0
    t3 = rows["T3"]
    assert t3["episodes"] == ct.CIRCLES and t3["found"] == ct.CIRCLES
    assert t3["latency_max"] is not None and t3["release_median"] is not None
    # what the rows are made of: scarab detect's own result, kept per trial
    detect = json.loads((tmp_path / "seed-servo_0" / "T3.detect.json").read_text())
    assert detect["mode"] == "continuous" and len(detect["legs"][0]["contact"]) == t3["rows"]
    table = ct.markdown_table(doc)
    assert table.count("\n") == 2 + len(SMALL_TRIALS) and "seed-servo#0" in table


def test_trials_repeat_the_loop_through_the_same_obstacle():
    log = ct.collect_trial(next(t for t in ct.TRIALS if t.name == "T4"))
    from lab.experiments.replay import contact_events

    assert len(contact_events(log.contact)) == ct.CIRCLES


@pytest.mark.parametrize("argv", [["realities", "detect", "--no-ours"],
                                  ["realities", "detect", "--realities", "banana"],
                                  ["realities", "detect", "--walk", "-1"]])
def test_bad_input_is_one_line(argv, tmp_path, capsys):
    assert main(argv + ["--json", str(tmp_path / "o.json")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "o.json").exists()
