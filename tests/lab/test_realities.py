"""Generated test realities: drawn reproducibly, physically consistent, each a world that logs
can be made in, and out of reach of the tools they test."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gait.robot import load_robot
from hal.emulator.servo_model import MotorConstants
from lab.datasets import DatasetSpec, collect
from lab.logio import read_log
from lab.realities.families import FAMILIES, draw, parse_realities
from lab.realities.withheld import outside_vocabulary

REPO = Path(__file__).resolve().parents[2]


def test_a_reality_is_drawn_the_same_every_time_and_instances_differ():
    for family in FAMILIES:
        assert draw(family, 3) == draw(family, 3)
        assert draw(family, 3) != draw(family, 4)


def test_every_drawn_servo_is_consistent_and_near_the_real_ones():
    base = load_robot().servo
    for family in FAMILIES:
        for index in range(40):
            s = draw(family, index).robot.servo
            MotorConstants.from_servo(s)  # raises on a servo whose friction outruns its motor
            assert 0.5 < s.no_load_speed / base.no_load_speed < 1.8, (family, index)
            assert 0.3 < s.rotor_inertia / base.rotor_inertia < 3.0, (family, index)


def test_each_family_changes_the_structure_it_names():
    v = {f: draw(f, 0).variant for f in FAMILIES}
    assert v["pd-firmware"].loop.kind == "pd"
    assert v["stribeck"].friction.kind == "stribeck"
    assert v["load-friction"].friction.kind == "load"
    assert v["worn-sensor"].sensor.distorts and v["worn-sensor"].gear_play > 0
    assert v["worn-sensor"].supply_resistance > 0
    assert v["servo-spread"].is_default and v["seed-servo"].is_default  # their difference is the servo


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_a_log_made_in_each_reality_differs_from_ours_and_records_its_world(family, tmp_path):
    reality = draw(family, 0)
    ours = collect(DatasetSpec("probe", targets=3, seed=5))
    theirs = collect(DatasetSpec("probe", targets=3, seed=5, variant=reality.variant), reality.robot)
    np.testing.assert_array_equal(ours.set[:50], theirs.set[:50])  # the same commands
    assert np.abs(ours.meas - theirs.meas).max() > 0.005  # a different servo answers them
    if not reality.variant.is_default:
        assert "world_variant" in theirs.meta
    from lab.datasets import write_dataset

    write_dataset(tmp_path / "log.csv", theirs)
    back = read_log(tmp_path / "log.csv")
    np.testing.assert_allclose(back.meas, theirs.meas, atol=1e-6)


def test_the_case_outside_the_vocabulary_adds_a_friction_structure_the_reference_lacks():
    for family in FAMILIES:
        r = draw(family, 0)
        field = outside_vocabulary(r).variant.friction.kind
        assert field != r.variant.friction.kind and field in ("stribeck", "load")
        assert outside_vocabulary(r).robot == r.robot


def test_parse_realities_names_a_bad_family_or_instance():
    assert [r.name for r in parse_realities(["stribeck#2", "pd-firmware"])] == ["stribeck#2", "pd-firmware#0"]
    assert len(parse_realities(["all"])) == len(FAMILIES)
    with pytest.raises(ValueError, match="unknown reality family 'mud'"):
        parse_realities(["mud"])
    with pytest.raises(ValueError, match="stribeck#x"):
        parse_realities(["stribeck#x"])
    r = subprocess.run([sys.executable, "-m", "lab.realities.families", "mud"], capture_output=True, text=True,
                       cwd=REPO, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_the_diagnosis_and_the_estimators_never_import_the_realities():
    """What is checked on a reality cannot have been fitted to it."""
    checked = [p for room in ("lab/gap", "estimator", "scarabd", "gait", "hal") for p in (REPO / room).rglob("*.py")]
    assert len(checked) > 50
    bad = [str(p.relative_to(REPO)) for p in checked if any(m.startswith("lab.realities") for m in _imports(p))]
    assert bad == []


def test_the_suite_runs_each_case_in_the_reality_and_judges_the_outside_case_by_unexplained(monkeypatch, tmp_path):
    """The runner's plumbing, with the diagnosis stubbed: every log is asked for in the
    reality's world, and the case outside the vocabulary counts as right only if unexplained."""
    from lab.gap import withheld
    from lab.realities import withheld as rw

    seen = []

    def fake_case(case, root, cal, reality=None):
        seen.append((case.name, reality.variant.friction.kind))
        status = "unexplained" if case.name == rw.OUTSIDE else ("none" if not case.truth else "named")
        top = case.truth[0] if case.truth else "none"
        return {"case": case.name, "truth": list(case.truth), "top1": top, "top1_correct": bool(case.truth),
                "named": list(case.truth), "status": status, "named_correct": True, "gap_before": 0.01,
                "shrink": 0.9, "top1_shrink": 0.9, "top1_shrink_above_floor": 0.9, "seconds": 0.0}

    monkeypatch.setattr(withheld, "calibration_for", lambda root, reality=None: {"reference_gap": {"total": 1e-4}})
    monkeypatch.setattr(withheld, "run_case", fake_case)
    out = rw.run_suite([draw("stribeck", 1)], tmp_path, draws=1, pairs=1)
    fam = out["realities"][0]
    assert fam["summary"]["outside_status"] == "unexplained"
    assert seen[-1] == (rw.OUTSIDE, "load") and all(kind == "stribeck" for _, kind in seen[:-1])
    assert fam["summary"]["visible_top1_accuracy"] == 1.0
    table = rw.markdown_table(out)
    assert "| stribeck#1 | 0.1 |" in table and "| unexplained |" in table


def test_scarab_collect_makes_a_log_in_a_reality_and_names_a_bad_one(tmp_path):
    scarab = str(Path(sys.executable).parent / "scarab")
    out = tmp_path / "st.csv"
    r = subprocess.run([scarab, "collect", "--targets", "2", "--reality", "stribeck#1", "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    log = read_log(out)
    assert log.meta["reality"] == "stribeck#1" and '"stribeck"' in log.meta["world_variant"]
    bad = subprocess.run([scarab, "collect", "--targets", "2", "--reality", "stribeck#one", "-o", str(tmp_path / "x.csv")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--reality" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "x.csv").exists()


def test_the_contact_table_shows_every_reality_with_its_sudden_change_rows():
    """The markdown of `scarab realities contact`: the must-show rows of each reality, then its
    rows after a sudden change with the first five swings and the holes apart."""
    from lab.realities.contact import markdown_table

    meets = {"recall": True, "premature": True, "median_latency": True, "all": True}
    fails = {**meets, "premature": False, "all": False}
    doc = {"realities": [{"reality": {"name": "stribeck#0"}, "benchmark": {"must_show": {
        "rows": [{"scenario": "mod:mud(t)", "estimator": "oe", "variant": "adapted", "recall": 1.0,
                  "premature_per_100_swings": 0.0, "median_latency": 2.0, "meets": meets}],
        "sudden_change": {"rows": [{"scenario": "mod:mud(t)", "variant": "spikes", "swings": 40, "recall": 0.975,
                                    "premature_per_100_swings": 2.5, "median_latency": 1.0, "meets": fails,
                                    "first": {"recall": 0.9, "premature": 1},
                                    "past_nominal": {"premature": 1, "swings": 6}}]},
    }}}]}
    table = markdown_table(doc)
    assert "| stribeck#0 | mud(t) | oe (adapted) | 100.0 % | 0.0 | 2.0 | yes |" in table
    assert "| stribeck#0 | mud(t) | spikes | 40 | 97.5 % | 2.5 | 1.0 | 90.0 %, 1 | 1 of 6 | no |" in table
