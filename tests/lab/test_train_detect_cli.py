"""`scarab collect`, `train` and `detect` end to end on a small generated log, and their errors."""
import json

import numpy as np
import pytest

from lab.logio import JointLog, read_log, write_log


@pytest.fixture(scope="module")
def work(tmp_path_factory, scarab):
    d = tmp_path_factory.mktemp("cli")
    assert scarab("collect", "--targets", 8, "--step", "1mm", "--seed", 2, "-o", d / "free.csv",
                  "--json", d / "collect.json") == 0
    assert scarab("train", d / "free.csv", "--kind", "linear", "-o", d / "linear.model", "--json", d / "train.json") == 0
    return d


def test_collect_writes_a_log_and_its_summary(work):
    log = read_log(work / "free.csv")
    summary = json.loads((work / "collect.json").read_text())
    assert summary["schema"] == "scarab-collect/1" and summary["rows"] == len(log) > 100
    assert log.contact is not None and summary["contact_rows"] == 0
    assert log.meta["interpolation"] == "1mm" and log.meta["leg"] == "LF"


def test_collect_with_an_effect_and_a_density(tmp_path, scarab):
    out = tmp_path / "w.csv"
    assert scarab("collect", "--targets", 2, "--density", "3/cm", "--effect", "payload:tibia:+0.031",
                  "--leg", "RM", "-o", out) == 0
    log = read_log(out)
    assert log.legs() == ("RM",) and "payload:tibia:0.031" in log.meta["effects"]


@pytest.mark.parametrize("args, words", [
    (["--step", "1mm", "--density", "3/cm"], "one of --step"),
    (["--density", "fast"], "not understood"),
    (["--effect", "payload:tibia:-1"], "payload"),
    (["--dataset", "nosuch"], "unknown dataset"),
    (["--leg", "XX"], "unknown leg"),
    (["--targets", "0"], "--targets"),
])
def test_collect_rejects_bad_input_in_one_line(tmp_path, args, words, scarab, error_line):
    assert scarab("collect", *args, "-o", tmp_path / "x.csv") == 2
    assert words in error_line()
    assert not (tmp_path / "x.csv").exists()


def test_collect_refuses_a_missing_output_directory(tmp_path, scarab, error_line):
    assert scarab("collect", "--targets", 1, "-o", tmp_path / "no" / "x.csv") == 2
    assert "does not exist" in error_line()


def test_train_detect_round_trip(work, scarab):
    train = json.loads((work / "train.json").read_text())
    assert train["schema"] == "scarab-train/1" and train["kind"] == "linear" and train["history"] == 5
    assert len(train["decision"]["margins"]) == 3 and train["leg"] == "LF"
    assert scarab("detect", work / "free.csv", "--estimator", f"linear:{work / 'linear.model'}",
                  "--json", work / "detect.json") == 0
    out = json.loads((work / "detect.json").read_text())
    assert out["schema"] == "scarab-detect/1" and out["joints"] == ["coxa", "femur", "tibia"]
    leg = out["legs"][0]
    n = len(read_log(work / "free.csv"))
    assert leg["leg"] == "LF" and leg["rows"] == n
    assert len(leg["t"]) == len(leg["expected"]) == len(leg["error"]) == len(leg["contact"]) == n
    assert np.abs(np.array(leg["error"])).max() < 0.05  # a one-step model of the data it learnt
    assert leg["score"]["events"] == 0 and leg["score"]["false_alarms"] <= 2


def test_train_oe_round_trip_as_the_recommended_kind(work, scarab):
    # `recommended` is our oe (registry.ALIASES): the name trains and loads it
    assert scarab("train", work / "free.csv", "--kind", "recommended", "-o", work / "oe.model",
                  "--json", work / "oe_t.json") == 0
    summary = json.loads((work / "oe_t.json").read_text())
    assert summary["kind"] == "oe" and summary["leg"] == "LF" and len(summary["decision"]["cusum_h"]) == 3
    for spec in (f"oe:{work / 'oe.model'}", f"recommended:{work / 'oe.model'}"):
        assert scarab("detect", work / "free.csv", "--estimator", spec, "--json", work / "oe.json") == 0
        assert json.loads((work / "oe.json").read_text())["legs"][0]["rows"] == len(read_log(work / "free.csv"))


def test_train_dynamic_round_trip(work, scarab):
    assert scarab("train", work / "free.csv", "--kind", "dynamic", "-o", work / "dyn.model") == 0
    assert scarab("detect", work / "free.csv", "--estimator", f"dynamic:{work / 'dyn.model'}",
                  "--sum-threshold", 0.044, "--json", work / "dyn.json") == 0
    out = json.loads((work / "dyn.json").read_text())
    assert out["decision"] == "sum_abs_error>0.044" and out["legs"][0]["score"]["false_alarms"] == 0


def _blocked(log: JointLog, joint: int = 2, span: int = 60):
    """The log cut where the joint's goal then moves most, its measurement frozen from there:
    a joint held by an obstacle while its goal moves on."""
    moves = [abs(log.set[k + span, joint] - log.set[k, joint]) for k in range(10, len(log) - span)]
    k = 10 + int(np.argmax(moves))
    meas = log.meas[: k + span].copy()
    meas[k:, joint] = meas[k, joint]
    contact = np.zeros(k + span, dtype=bool)
    contact[k + 1:] = True
    return JointLog(dict(log.meta), log.t[: k + span], log.leg[: k + span], log.joints, log.set[: k + span],
                    meas, contact), k


def test_detect_flags_a_synthetic_blocked_joint(work, scarab):
    blocked, k = _blocked(read_log(work / "free.csv"))
    write_log(work / "blocked.csv", blocked)
    results = {}
    for name, spec in (("dynamic", "dynamic"), ("threshold", "threshold"),
                       ("linear", f"linear:{work / 'linear.model'}")):
        assert scarab("detect", work / "blocked.csv", "--estimator", spec, "--json", work / f"b_{name}.json") == 0
        results[name] = json.loads((work / f"b_{name}.json").read_text())["legs"][0]["score"]
    dyn = results["dynamic"]
    assert dyn["events"] == 1 and dyn["detected"] == 1 and dyn["latency_ticks"]["median"] <= 15
    assert dyn["sustained_recall"] > 0.7 and dyn["false_alarms"] == 0
    assert results["threshold"]["detected"] == 1
    assert results["linear"]["detected"] == 1  # whether it holds on is the experiments' question


def test_malformed_log_names_the_line(tmp_path, work, scarab, error_line):
    text = (work / "free.csv").read_text().splitlines()
    text[4] = text[4].replace(",", ",x", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(text) + "\n")
    for argv in (("train", bad, "--kind", "linear", "-o", tmp_path / "m"),
                 ("detect", bad, "--estimator", "threshold", "--json", tmp_path / "d.json")):
        assert scarab(*argv) == 2
        assert f"{bad}:5:" in error_line()
    assert not (tmp_path / "m").exists() and not (tmp_path / "d.json").exists()


def test_missing_files_are_one_line_errors(tmp_path, work, scarab, error_line):
    assert scarab("train", tmp_path / "none.csv", "--kind", "linear", "-o", tmp_path / "m") == 2
    assert "cannot read" in error_line()
    assert scarab("detect", work / "free.csv", "--estimator", f"linear:{tmp_path / 'none.model'}",
                  "--json", tmp_path / "d.json") == 2
    assert "not found" in error_line()
    assert not (tmp_path / "d.json").exists()


def test_tampered_and_foreign_models_are_refused(tmp_path, work, scarab, error_line):
    data = bytearray((work / "linear.model").read_bytes())
    i = data.find(b"__checksum__")  # flip a byte well inside the archive, away from its header
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "tampered.model").write_bytes(bytes(data))
    assert i > 0
    assert scarab("detect", work / "free.csv", "--estimator", f"linear:{tmp_path / 'tampered.model'}",
                  "--json", tmp_path / "d.json") == 2
    line = error_line()
    assert "tampered.model" in line and any(w in line for w in ("checksum", "damaged", "not a"))
    (tmp_path / "pickle.model").write_bytes(b"\x80\x04K\x01.")
    assert scarab("detect", work / "free.csv", "--estimator", f"linear:{tmp_path / 'pickle.model'}") == 2
    assert "pickle" in error_line()
    assert not (tmp_path / "d.json").exists()


def test_wrong_kinds_are_refused(tmp_path, work, scarab, error_line):
    assert scarab("detect", work / "free.csv", "--estimator", f"poly:{work / 'linear.model'}") == 2
    assert "holds a 'linear' model, not 'poly'" in error_line()
    assert scarab("detect", work / "free.csv", "--estimator", "banana") == 2
    assert "unknown estimator kind" in error_line()
    assert scarab("train", work / "free.csv", "--kind", "threshold", "-o", tmp_path / "m") == 2
    assert "no model to train" in error_line()
    assert scarab("train", work / "free.csv", "--kind", "banana", "-o", tmp_path / "m") == 2
    assert "unknown estimator kind" in error_line()
    assert scarab("train", work / "free.csv", "--kind", "dynamic", "--history", 3, "-o", tmp_path / "m") == 2
    assert "--history" in error_line()
    assert not (tmp_path / "m").exists()


def test_train_on_several_logs_and_leg_selection(tmp_path, work, scarab, error_line):
    assert scarab("train", work / "free.csv", work / "free.csv", "--kind", "poly", "--history", 2,
                  "--leg", "LF", "-o", tmp_path / "p.model", "--json", tmp_path / "p.json") == 0
    summary = json.loads((tmp_path / "p.json").read_text())
    n = len(read_log(work / "free.csv"))
    assert summary["rows"] == 2 * n and summary["training"]["samples"] == 2 * (n - 2)  # no window spans the join
    assert scarab("train", work / "free.csv", "--kind", "linear", "--leg", "RR", "-o", tmp_path / "q") == 2
    assert "no rows of leg RR" in error_line()


@pytest.fixture(scope="module")
def trial_work(tmp_path_factory, scarab):
    """oe trained on free motion at the trials' foot speed, and a foot plate met by the circle
    three times without a stop (lab/experiments/continuous_trials.py)."""
    from lab.datasets import write_dataset
    from lab.experiments.continuous_trials import TRIALS, collect_trial

    d = tmp_path_factory.mktemp("continuous")
    assert scarab("collect", "--targets", 150, "--step", "3mm", "--seed", 1, "-o", d / "free3.csv") == 0
    assert scarab("train", d / "free3.csv", "--kind", "oe", "--air-swings", 0, "-o", d / "free3.oe") == 0
    write_dataset(d / "T3.csv", collect_trial(next(t for t in TRIALS if t.name == "T3")))
    return d


def test_detect_takes_a_segment_as_one_continuous_trajectory(trial_work, scarab):
    d = trial_work
    assert scarab("detect", d / "T3.csv", "--estimator", f"oe:{d / 'free3.oe'}", "--json", d / "c.json") == 0
    out = json.loads((d / "c.json").read_text())
    assert out["mode"] == "continuous"
    leg = out["legs"][0]
    assert len(leg["contact"]) == leg["rows"] and set(leg["contact"]) <= {0, 1}
    eps = leg["episodes"]
    assert len(eps) == 3 and all(e["latency"] is not None for e in eps)  # each circle's contact
    assert all(e["release"] is not None for e in eps[:2])  # released after the first two
    runs = leg["flag_runs"]
    assert sum(b - a + 1 for a, b in runs) == sum(leg["contact"])
    fr = leg["free_rows_flagged"]
    assert fr["free_rows"] == leg["rows"] - sum(leg["ground_truth"]) and fr["fraction"] < 0.1


def test_detect_swings_keeps_the_gait_rule(trial_work, scarab):
    d = trial_work
    assert scarab("detect", d / "T3.csv", "--estimator", f"oe:{d / 'free3.oe'}", "--swings", "--json", d / "s.json") == 0
    assert scarab("detect", d / "T3.csv", "--estimator", f"oe:{d / 'free3.oe'}", "--json", d / "c.json") == 0
    swings, cont = (json.loads((d / f"{n}.json").read_text()) for n in ("s", "c"))
    assert swings["mode"] == "swings"
    # as one swing a detection is final: the flag stays on long after the first lift-off
    assert swings["legs"][0]["free_rows_flagged"]["flagged"] > cont["legs"][0]["free_rows_flagged"]["flagged"]


def test_detect_without_a_continuous_mode_says_swings(work, scarab):
    assert scarab("detect", work / "free.csv", "--estimator", "threshold", "--json", work / "t.json") == 0
    assert json.loads((work / "t.json").read_text())["mode"] == "swings"
