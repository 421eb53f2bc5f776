"""`scarab detect` on a walking robot's all-leg log (`scarab collect --walk`), with a model a
user trains on free motion on the block (the gait's swing, `--air-swings 0`): every leg's
stances (touchdown to lift-off) are found within 3 rows, the flag releases after lift-off, few
swing rows are flagged. One LF model serves every leg. docs/detect.md, "A walking robot's log"."""
from __future__ import annotations

import json

import pytest

from lab.experiments.walking_trials import walk_summary
from lab.logio import read_log

WALK_M = 0.3  # flat: ~17 s of walking, 6-7 stances per leg


@pytest.fixture(scope="module")
def walked(tmp_path_factory, scarab):
    d = tmp_path_factory.mktemp("walk")
    assert scarab("collect", "--walk", WALK_M, "-o", d / "walk.csv",
                  "--json", d / "collect.json") == 0
    return d


@pytest.mark.slow
def test_every_legs_stances_are_found_on_a_walk(walked, scarab):
    d = walked
    assert scarab("collect", "--dataset", "triangle", "-o", d / "swing.csv") == 0
    assert scarab("train", d / "swing.csv", "--kind", "recommended", "--air-swings", 0, "-o", d / "lf.model") == 0
    assert scarab("detect", d / "walk.csv", "--estimator", f"recommended:{d / 'lf.model'}",
                  "--json", d / "detect.json") == 0
    doc = json.loads((d / "detect.json").read_text())
    assert doc["schema"] == "scarab-detect/1" and doc["mode"] == "continuous"
    summary = walk_summary(doc)
    assert set(summary) == {"LF", "LM", "LR", "RF", "RM", "RR", "all"}
    for leg, row in summary.items():
        assert row["stances"] >= 4, leg
        assert row["found_within"] == row["stances"], (leg, row)  # every touchdown within 3 rows
        assert row["release"]["max"] is not None and row["release"]["max"] <= 8, (leg, row)  # off after lift-off
        assert row["free_flagged"] <= 0.06, (leg, row)  # measured <= 3.0 % per leg on this walk
    assert summary["all"]["free_flagged"] <= 0.03, summary["all"]  # measured 1.8 %
    for leg in doc["legs"]:  # the flag stays on through the stance (measured 87-92 % of its rows)
        assert leg["score"]["sustained_recall"] >= 0.7, (leg["leg"], leg["score"])


@pytest.mark.slow  # the walk: ~6 s
def test_a_walk_log_holds_every_leg_through_stance_and_swing(walked):
    log = read_log(walked / "walk.csv")
    summary = json.loads((walked / "collect.json").read_text())
    assert summary["schema"] == "scarab-collect/1" and summary["rows"] == len(log)
    assert log.legs() == ("LF", "LM", "LR", "RF", "RM", "RR")
    assert float(log.meta["walk_m"]) >= WALK_M and log.meta["terrain"] == "flat"
    for leg in log.legs():
        part = log.select_leg(leg)
        assert len(part) == len(log) // 6 and len(part.segment_bounds()) == 1  # one trajectory per leg
        assert 0.3 < part.contact.mean() < 0.9, leg  # stances and swings both


@pytest.mark.parametrize("argv", [["--walk", "0"], ["--walk", "1", "--leg", "RM"], ["--walk", "1", "--gait", "trot"],
                                  ["--terrain", "rough"]])
def test_bad_walk_input_is_one_line_and_writes_nothing(argv, tmp_path, scarab, error_line):
    assert scarab("collect", *argv, "-o", tmp_path / "w.csv") == 2
    assert error_line()
    assert not (tmp_path / "w.csv").exists()
