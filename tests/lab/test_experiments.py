"""Every seed experiment on a tiny configuration: it runs, its JSON and PNGs are well formed, and
the numbers that must hold even on a few seconds of data do (e.g. one-step linear < analytic)."""
import dataclasses
import json

import numpy as np
import pytest

from lab import experiments
from lab.experiments.context import PROFILES, Context, ExperimentResult
from lab.experiments.replay import contact_events, runs, score
from lab.experiments.report import render_report, result_json, write_outputs

TEST_PROFILE = dataclasses.replace(PROFILES["tiny"], density_targets=4, history_sizes=(1, 3), hidden_sizes=(10, 40),
                                   relu_max_iter=40, size_seconds=(0.5, 3), walk_distance=0.05)
SLOW = {"interpolation", "deployment", "structure", "probes"}


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    from lab import datasets as ds

    cache = ds.DatasetCache(tmp_path_factory.mktemp("cache"))
    return Context(TEST_PROFILE, cache, jobs=1, say=lambda msg: None)


@pytest.fixture(scope="module")
def results(ctx):
    return {}


def run(ctx, results, name) -> ExperimentResult:
    if name not in results:
        results[name] = experiments.run_one(name, ctx)
    r = results[name]
    assert r.name == name and r.title and r.section
    assert r.figures, "every experiment makes a figure"
    for stem, data in r.figures.items():
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 150_000, stem
        assert f"{{fig:{stem}}}" in r.markdown, stem
    assert r.findings and all(f.holds in (True, False, None) for f in r.findings)
    json.dumps(result_json([r], ctx, 1.0), allow_nan=False)  # serialisable, no NaN
    return r


def test_datasets(ctx, results):
    r = run(ctx, results, "datasets")
    t3 = {d["name"]: d for d in r.data["table3"]}
    assert len(t3) == 8 and all(d["rows"] > 100 for d in t3.values())
    assert t3["rubber(f)"]["free_run_ratio"] > 1.5  # the band on the femur changes the dynamics
    assert {o["name"] for o in r.data["others"]} >= {"T1", "T6", "1-10ppcm", "triangle+2cm"}


def test_precision_regressors_beat_the_analytic_baseline_one_step(ctx, results):
    r = run(ctx, results, "precision")
    s = r.data["scores"]
    assert s["linear"]["one_step"]["crmse"] < s["dynamic"]["one_step"]["crmse"]
    assert all(np.isfinite(s[k]["free_run"]["crmse"]) for k in s)
    assert r.data["seed"]["table4_crmse"]["dynamic"] == 0.0633


def test_history_and_hidden(ctx, results):
    h = run(ctx, results, "history")
    assert len(h.data["crmse"]["linear"]) == len(TEST_PROFILE.history_sizes)
    assert all(len(g) == TEST_PROFILE.relu_repeats for g in h.data["crmse"]["relu"])
    hid = run(ctx, results, "hidden")
    assert hid.data["hidden"] == list(TEST_PROFILE.hidden_sizes) and hid.data["best"] in TEST_PROFILE.hidden_sizes


def test_generalization(ctx, results):
    r = run(ctx, results, "generalization")
    assert len(r.data["crmse"]) == 8
    assert all(v["linear"] > 0 for v in r.data["crmse"].values())


def test_training_size_and_timing(ctx, results):
    r = run(ctx, results, "training-size")
    assert len(r.data["crmse"]["linear"]) == len(TEST_PROFILE.size_seconds)
    t = run(ctx, results, "timing")
    med = t.data["per_call_median_us"]
    assert set(med) == {"threshold", "dynamic", "linear", "poly", "relu"} and all(v > 0 for v in med.values())
    assert med["linear"] < med["dynamic"]  # a dot product against ten Euler substeps
    assert t.data["runs"] == TEST_PROFILE.timing_runs and len(t.data["loadavg_before"]) == 3


def test_contact_trials(ctx, results):
    r = run(ctx, results, "contact")
    trials = r.data["trials"]
    assert list(trials) == ["T1", "T2", "T3", "T4", "T5", "T6"]
    assert trials["T1"]["contact_rows"] == 0 and all(trials[t]["contact_rows"] > 0 for t in ("T2", "T5"))
    assert r.data["sustained_recall"]["dynamic"] > 0.7  # the free-running model holds a contact
    assert trials["T2"]["dynamic"]["seed_rule"]["detected"] == 1


def test_velocity(ctx, results):
    r = run(ctx, results, "velocity")
    p99 = r.data["density_p99"]
    assert p99["1ppcm"][1] > p99["10ppcm"][1]  # fewer points per cm, faster joints
    assert r.data["share_beyond_vanilla_p99"]["circle (T1)"] > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW))
def test_slow_experiments(ctx, results, name):
    r = run(ctx, results, name)
    if name == "interpolation":
        mat = r.data["crmse"]["linear"]
        assert len(mat) == 11 and all(mat[i][i] is None for i in range(11))
    if name == "structure":
        assert len(r.data["labels"]) == 30 and r.data["labels"][-1] == "tm0"
    if name == "probes":
        probes = r.data["probes"]
        assert all(0.7 < probes["set"][j]["dynamic"]["gain"] < 1.5 for j in ("coxa", "femur", "tibia"))  # follows goals
        assert all(np.isfinite(probes["measured"][j]["linear"]["gain"]) for j in ("coxa", "femur", "tibia"))
    if name == "deployment":
        assert set(r.data["walks"]) == {"threshold", "dynamic", "linear", "linear 1-10ppcm"}
        assert r.data["block"]["dynamic"]["events"] > 0


def test_report_and_outputs(ctx, results, tmp_path):
    for name in ("datasets", "precision", "contact"):
        run(ctx, results, name)
    chosen = [results[n] for n in experiments.names() if n in results]
    doc = render_report(chosen, ctx, 12.0, figures_dir=str(tmp_path / "fig"), report_path=str(tmp_path / "r.md"))
    assert doc.startswith("# Reproducing the seed thesis")
    assert "## Headline" in doc and "0.0633" in doc and "](fig/precision.png)" in doc
    write_outputs(chosen, ctx, 12.0, json_path=str(tmp_path / "r.json"), plots_dir=str(tmp_path / "fig"),
                  report_path=str(tmp_path / "r.md"), document=doc)
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["schema"] == "scarab-experiment/1" and "precision" in out["experiments"]
    assert (tmp_path / "fig" / "precision.png").stat().st_size > 1000


def test_replay_scoring():
    truth = np.zeros(30, dtype=bool)
    truth[5:10] = truth[11:14] = truth[20:25] = True  # a bounce (gap of 1) and a second contact
    assert contact_events(truth) == [(5, 13), (20, 24)]
    flag = np.zeros(30, dtype=bool)
    flag[6] = flag[27] = True  # the first event at latency 1; the second one late, in its grace
    flag[0:2] = True  # a false alarm
    s = score(flag, truth)
    assert s["events"] == 2 and s["detected"] == 2 and s["latency_ticks"]["max"] == 7
    assert s["recall_within"] == 0.5 and s["false_alarms"] == 1 and s["false_alarm_rows"] == 2
    assert s["sustained_recall"] == pytest.approx(1 / 13)
    assert runs(np.array([1, 1, 0, 1], dtype=bool)) == [(0, 1), (3, 3)]


def scarab(*argv) -> int:
    from lab.cli import toolbox

    saved = toolbox.SUBCOMMAND_MODULES
    toolbox.SUBCOMMAND_MODULES = tuple(dict.fromkeys(saved + ("lab.cli.experiment",)))
    try:
        return toolbox.main([str(a) for a in argv])
    finally:
        toolbox.SUBCOMMAND_MODULES = saved


def test_experiment_command(ctx, tmp_path, capsys):
    args = ["--profile", "tiny", "--cache", ctx.cache.root, "--jobs", 1]
    assert scarab("experiment", "precision", *args, "--json", tmp_path / "p.json", "--plots", tmp_path / "figs") == 0
    assert json.loads((tmp_path / "p.json").read_text())["experiments"]["precision"]["scores"]
    assert (tmp_path / "figs" / "precision.png").is_file() and (tmp_path / "figs" / "precision.md").is_file()
    capsys.readouterr()
    assert scarab("experiment", "nosuch", "--json", tmp_path / "x.json") == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert scarab("experiment", "precision", "--profile", "huge", "--json", tmp_path / "x.json") == 2
    assert scarab("experiment", "precision", "--json", tmp_path / "no" / "x.json") == 2
    assert not (tmp_path / "x.json").exists()
    assert scarab("experiment", "list") == 0
    assert "interpolation" in capsys.readouterr().out
