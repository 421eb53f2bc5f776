"""`scarab realities detect`'s walking log (lab/experiments/continuous_trials.py, `run_walks`) in
one reality, small: oe trained in that world on the gait's swing on the block, a short flat walk
in that world, `scarab detect` on every leg, the per-leg summary in the result and its table."""
from __future__ import annotations

import json

import pytest

from gait.robot import LEG_NAMES
from lab.datasets import DatasetSpec
from lab.experiments import continuous_trials as ct
from lab.realities.families import draw

WALK_M = 0.3  # flat: ~17 s of walking, 5-7 stances per leg
# the gait's swing on the block, 3 cycles instead of the catalogue's 5 (training time)
SMALL_TRIANGLE = DatasetSpec("triangle-small", behaviour="triangle", cycles=3)


@pytest.mark.slow  # triangle, training, the walk, detect: ~25 s
def test_walk_in_one_reality_finds_every_legs_stances(tmp_path):
    doc = ct.run([draw("seed-servo", 0)], tmp_path, include_ours=False, trials=(), walk=WALK_M,
                 terrains=("flat",), walk_train=SMALL_TRIANGLE)
    assert doc["schema"] == ct.SCHEMA and doc["complete"] and doc["walk_m"] == WALK_M
    (fam,) = doc["realities"]
    assert fam["reality"]["name"] == "seed-servo#0" and fam["trials"] == []
    walk = fam["walk"]
    assert walk["training"]["dataset"] == "triangle-small" and walk["training"]["rows"] > 0
    (row,) = walk["walks"]
    assert row["terrain"] == "flat" and row["failed"] is None and row["walked_m"] >= WALK_M
    assert row["gait_estimator"] in ("reality-trained", "shipped")
    legs = row["legs"]
    assert set(legs) == {*LEG_NAMES, "all"}
    for leg in LEG_NAMES:
        s = legs[leg]
        assert s["stances"] >= 4, (leg, s)
        assert s["missed"] == 0 and s["latency"]["median"] <= 3, (leg, s)  # touchdowns found at once
        assert s["free_flagged"] <= 0.10, (leg, s)  # the flag goes off in the swing (measured <= 5 %)
    a = legs["all"]
    assert a["found_within"] >= 0.8 * a["stances"], a
    assert a["free_flagged"] <= 0.05, a
    assert len(row["late"]) == len(LEG_NAMES)
    assert sum(map(len, row["late"].values())) == a["stances"] - a["found_within"]
    # what the summary is made of: scarab detect's own result on the walk, kept
    detect = json.loads((tmp_path / "seed-servo_0" / f"walk-flat-{WALK_M:g}m.detect.json").read_text())
    assert detect["mode"] == "continuous" and [leg["leg"] for leg in detect["legs"]] == list(LEG_NAMES)
    table = ct.walk_table(doc)
    assert table.count("\n") == 2 + len(LEG_NAMES) + 1 and "seed-servo#0 | flat 0.3 m" in table
    assert table in ct.markdown_table(doc)
