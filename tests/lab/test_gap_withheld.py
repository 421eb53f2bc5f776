"""The withheld-effect suite of `scarab gap` (issue 7, "Must show"): logs made in the MuJoCo
world with DESIGN 5.3 effects at random sites and magnitudes (seeded; ranges in
lab/gap/withheld.py), diagnosed blind by the fast leg plant against a vanilla reference.
Slow: 10 diagnoses of ~15-90 s each on this machine; the logs are generated once per session."""
from __future__ import annotations

import json
import multiprocessing
import shutil
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from lab.gap import withheld

pytestmark = pytest.mark.slow
SCARAB = [str(Path(sys.executable).parent / "scarab")]
SEED = 20261212  # drawn once; the ranges are the physical ones, not tuned per draw


def withheld_min_gap() -> float:
    from lab.gap.diagnose import MIN_GAP_QUANTA
    from hal.ax12 import RAD_PER_TICK

    return MIN_GAP_QUANTA * RAD_PER_TICK


@pytest.fixture(scope="session")
def suite_dir(tmp_path_factory, withheld_reference):
    root = tmp_path_factory.mktemp("gap-withheld")
    shutil.copyfile(withheld_reference[0], root / "reference.csv")  # what ensure_reference writes
    return root


@pytest.fixture(scope="session")
def calibration(withheld_reference):
    return withheld_reference[1]  # withheld.calibration_for on that reference (tests/conftest.py)


@pytest.fixture(scope="session")
def single_rows(suite_dir, calibration):
    """Every effect once (8 logs, the first rows of the table in docs/gap.md), diagnosed blind."""
    cases = [c for c in withheld.draw_cases(SEED, draws=1, pairs=0, offsets=0) if c.truth]
    # independent diagnoses, one per core (each is single-threaded numpy): halves the wall time
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(withheld.run_case, cases, [suite_dir] * len(cases), [calibration] * len(cases)))


def _detail(rows) -> str:
    return "\n".join(f"{r['case']}: truth {r['truth']} top1 {r['top1']} shrink {r['top1_shrink']} "
                      f"gap before {r['gap_before']}" for r in rows)


def test_single_effects_are_named_with_their_site(single_rows):
    # Issue 7: top-1 effect and site right in >= 90 % of the single-effect logs whose gap the
    # diagnosis itself finds worth explaining (decided from the log, not the truth); the others
    # (e.g. a torque cap the motion never reaches) say none.
    summary = withheld.summarize(single_rows)
    assert summary["visible_top1_accuracy"] >= 0.9, _detail(single_rows)
    assert all(r["status"] == "none" for r in single_rows if r["gap_before"] < withheld_min_gap()), _detail(single_rows)


def test_held_out_gap_shrinks_by_70_percent_when_the_effect_is_right(single_rows):
    # Issue 7: plain held-out shrink >= 70 % whenever top-1 is right (backlash: next test)
    rows = [r for r in single_rows if r["top1_correct"] and not r["truth"][0].startswith("backlash")]
    assert rows and all(r["top1_shrink"] >= 0.7 for r in rows), _detail(rows)


def test_held_out_gap_shrinks_by_70_percent_when_backlash_is_right(single_rows):
    # Kept apart from the test above: a loose joint's limit cycle is chaotic, and its replay
    # needs the coupled friction-and-tooth solve at 1 kHz and the start state fitted on each
    # segment's history (docs/gap.md, "Backlash"); this draw is a loose tibia.
    rows = [r for r in single_rows if r["top1_correct"] and r["truth"][0].startswith("backlash")]
    assert rows and all(r["top1_shrink"] >= 0.7 for r in rows), _detail(rows)


def test_vanilla_against_vanilla_says_none(suite_dir, calibration):
    row = withheld.run_case(withheld.Case("vanilla", (), (), 4242), suite_dir, calibration)
    assert row["status"] == "none" and row["named"] == []


def test_cli_names_a_spring_and_writes_json_and_report(suite_dir, tmp_path):
    case = withheld.Case("rubber_f", ("spring:femur:0.2,-1.0",), ("spring:femur",), 4343)
    log = withheld.ensure_log(case, suite_dir)
    p = subprocess.run([*SCARAB, "gap", str(log), "--reference", str(suite_dir / "reference.csv"),
                        "--json", str(tmp_path / "gap.json"), "--report", str(tmp_path / "rep")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    r = json.loads((tmp_path / "gap.json").read_text())
    assert r["schema"] == "scarab-gap/1"
    assert set(r["gap_before"]) >= {"per_joint", "total"} and r["localization"] and r["candidates"]
    assert {"effect", "site", "params", "gap_after", "shrink"} <= set(r["candidates"][0])
    v = r["verdict"]
    assert [(e["effect"], e["site"]) for e in v["effects"]] == [("spring", "femur")]
    assert v["shrink"] == pytest.approx(1 - v["gap_after"]["total"] / r["gap_before"]["total"])
    assert v["shrink"] >= 0.7
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "spring" in report and all((tmp_path / "rep" / f).is_file() for f in ("heatmap.png", "before_after.png", "gap.png"))
