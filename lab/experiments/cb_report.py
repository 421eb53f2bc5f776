"""Contact benchmark: figures, the markdown report, and writing the outputs.

`figures(doc)` and `render(doc, ...)` are pure (a scarab-contact-benchmark/1 document in, PNG
bytes and markdown out); `write_outputs` writes them at the end, each file through a temporary
file and a rename.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from lab.experiments import plotting
from lab.experiments.report import fmt, md_table

FIGURES = ("contact-benchmark-recall", "contact-benchmark-latency")
LATENCY_CAP = 10  # ticks: longer latencies share the last bin
COLORS = {"threshold": "#9467bd", "dynamic": "#555555", "linear": "#1f77b4", "poly": "#ff7f0e",
          "relu": "#2ca02c", "oe": "#d62728"}


ADAPTIVE_VARIANTS = ("adapted", "changed", "spikes")  # the variants of estimators that adapt
VARIANT_NAMES = {"adapted": "adapted", "changed": "after a change", "spikes": "after a change, spikes"}


def _series(doc: dict) -> list[tuple[str, str]]:
    """(estimator, variant) pairs in display order: each estimator, then its adaptive variants."""
    out = []
    for kind, e in doc["estimators"].items():
        out.append((kind, "vanilla"))
        if e["adapts"]:
            out += [(kind, v) for v in ADAPTIVE_VARIANTS]
    return out


def _name(doc: dict, kind: str, variant: str) -> str:
    label = doc["estimators"][kind]["label"]
    return f"{label}, {VARIANT_NAMES[variant]}" if variant in VARIANT_NAMES else label


def _row(doc: dict, scenario: str, kind: str, variant: str) -> dict | None:
    for r in doc["results"]:
        if (r["scenario"], r["estimator"], r["variant"]) == (scenario, kind, variant):
            return r
    return None


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def figures(doc: dict) -> dict[str, bytes]:
    scen = [s["id"] for s in doc["scenarios"]]
    series = _series(doc)
    n = len(series)
    width = 0.8 / max(n, 1)
    x = np.arange(len(scen))
    fig, ax = plotting.figure(max(9.0, 1.1 * len(scen) + 3), 7.0, 2, 1, sharex=True)
    for i, (kind, variant) in enumerate(series):
        rec, pre = [], []
        for s in scen:
            r = _row(doc, s, kind, variant)
            ok = r is not None and r["status"] == "ok"
            rec.append(100 * r["recall"] if ok and r["recall"] is not None else np.nan)
            pre.append(r["premature_per_100_swings"] if ok and r["premature_per_100_swings"] is not None else np.nan)
        kw = {"color": COLORS.get(kind, "#000000"),
              "hatch": {"adapted": "//", "changed": "..", "spikes": "xx"}.get(variant),
              "alpha": 0.6 if variant in ADAPTIVE_VARIANTS else 0.9, "edgecolor": "white"}
        ax[0, 0].bar(x + (i - (n - 1) / 2) * width, rec, width, label=_name(doc, kind, variant), **kw)
        ax[1, 0].bar(x + (i - (n - 1) / 2) * width, pre, width, **kw)
    ax[0, 0].axhline(99, color="k", ls=":", lw=1)
    ax[0, 0].set(ylabel="touchdown recall [%]", ylim=(0, 105),
                 title="Recall (detected within 3 ticks) and premature stops, per scenario")
    ax[1, 0].axhline(1, color="k", ls=":", lw=1)
    ax[1, 0].set(ylabel="premature stops / 100 swings")
    ax[1, 0].set_yscale("symlog", linthresh=1)
    ax[1, 0].set_xticks(x, scen, rotation=30, ha="right", fontsize=8)
    ax[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    out = {FIGURES[0]: plotting.png(fig)}

    groups = (("terrain", "flat, steps, rough (vanilla legs)", "vanilla"),
              ("modification", "Table 3 modifications, trained on vanilla", "vanilla"),
              ("modification", "Table 3 modifications, after adaptation", "adapted"),
              ("modification", "the same, from the first swing after a change", "changed"))
    fig, ax = plotting.figure(15, 4.2, 1, len(groups), sharey=True)
    kinds = list(doc["estimators"])
    for g, (group, title, variant) in enumerate(groups):
        a = ax[0, g]
        ids = [s["id"] for s in doc["scenarios"] if s["group"] == group]
        bins = np.arange(LATENCY_CAP + 1)
        for kind in kinds:
            lat = []
            for s in ids:
                r = _row(doc, s, kind, variant)
                if r is not None and r["status"] == "ok":
                    lat += r["latencies"]
            if not lat:
                continue
            counts = np.bincount(np.minimum(lat, LATENCY_CAP), minlength=LATENCY_CAP + 1)
            a.plot(bins, 100 * counts / len(lat), marker="o", ms=3, lw=1.2, color=COLORS.get(kind, "#000000"),
                   label=f"{kind} (n={len(lat)})")
        a.axvline(2, color="k", ls=":", lw=1)
        a.set_xticks(bins, [str(b) for b in bins[:-1]] + [f">={LATENCY_CAP}"], fontsize=8)
        a.set(title=title, xlabel="detection latency [ticks after the contact is observable]")
        a.title.set_fontsize(9)
        a.xaxis.label.set_fontsize(8)
        a.legend(fontsize=7)
    ax[0, 0].set_ylabel("share of detections [%]")
    out[FIGURES[1]] = plotting.png(fig)
    return out


def _figure_link(stem: str, figures_dir: str | None, report_path: str | None) -> str:
    if figures_dir is None:
        return f"`{stem}.png` (no --plots directory given)"
    base = Path(report_path).parent if report_path else Path(".")
    rel = os.path.relpath(Path(figures_dir) / f"{stem}.png", base)
    return f"![{stem}]({Path(rel).as_posix()})"


def _must_show_md(doc: dict) -> str:
    ms = doc["must_show"]
    c = ms["criteria"]
    rows = []
    for r in ms["rows"]:
        m = r["meets"]
        mark = lambda ok: "n/a" if ok is None else ("yes" if ok else "**no**")  # noqa: E731
        rows.append([r["scenario"][4:], _name(doc, r["estimator"], r["variant"]),
                     f"{_pct(r['recall'])} ({mark(m['recall'])})",
                     f"{fmt(r['premature_per_100_swings'], 3)} ({mark(m['premature'])})",
                     f"{fmt(r['median_latency'], 3)} ({mark(m['median_latency'])})",
                     "yes" if r["fell"] else "no", "**meets all**" if m["all"] else "fails"])
    if not rows:
        return "The must-show needs the `oe` and `linear` estimators and at least one modification; not run."
    summary = "; ".join(f"{k}: {s['meeting_all']} of {s['modifications']} modifications meet all three"
                        for k, s in ms["summary"].items())
    verdict = {True: "**holds** in this run", False: "**does not hold** in this run",
               None: "cannot be judged (an estimator is missing)"}[ms["holds"]]
    return "\n\n".join([
        "\"Seed\" marks the estimators of the seed thesis (J. Kubík, *Learnable state estimator for multi-legged "
        "robot*, Master's thesis, CTU Prague, 2021; see [architecture.md](architecture.md)). "
        f"Rough terrain, tripod gait, triangular swings, every leg modified as in its Table 3; every estimator "
        f"trained on the vanilla (unmodified) leg only. Criteria: recall >= {100 * c['min_recall']:g} %, "
        f"premature stops <= {c['max_premature_per_100_swings']:g} per 100 swings, median latency <= "
        f"{c['max_median_latency_ticks']:g} ticks.",
        md_table(["modification", "estimator", "recall", "premature / 100 swings", "median latency [ticks]",
                  "fell", "verdict"], rows),
        f"{summary}. The claim ({ms['holds_means']}) {verdict}."
        + (f" It holds on {', '.join(ms.get('holds_on') or []) or 'no modification'}"
           + (f" and not on {', '.join(ms['fails_on'])}" if ms.get("fails_on") else "") + "."
           if ms["holds"] is not None else ""),
    ])


def _sudden_change_md(doc: dict) -> str:
    sc = doc["must_show"].get("sudden_change") or {}
    if not sc.get("rows"):
        return "Not run (needs an estimator that adapts and at least one modification)."
    c = doc["must_show"]["criteria"]
    mark = lambda ok: "n/a" if ok is None else ("yes" if ok else "**no**")  # noqa: E731

    def part(p):
        if not p:
            return "n/a"
        return (f"{p['swings']} swings: {_pct(p['recall'])}, {p['premature']} premature "
                f"({fmt(p['premature_per_100_swings'], 3)} per 100), median {fmt(p['median_latency'], 3)}")

    rows = []
    for r in sc["rows"]:
        m = r["meets"]
        sp = r.get("spikes")
        hole = r.get("past_nominal") or {}
        rows.append([r["scenario"][4:], _name(doc, r["estimator"], r["variant"]),
                     f"{_pct(r['recall'])} ({mark(m['recall'])})",
                     f"{fmt(r['premature_per_100_swings'], 3)} ({mark(m['premature'])})",
                     f"{fmt(r['median_latency'], 3)} ({mark(m['median_latency'])})",
                     part(r.get("first")), part(r.get("later")),
                     f"{hole.get('premature', 'n/a')} of {hole.get('swings', 'n/a')}",
                     "none" if not sp else f"{sp['during_descent']} in descents ({sp['injected']} in all)",
                     "**meets all**" if m["all"] else "fails"])
    verdict = {True: "**holds** in this run", False: "**does not hold** in this run", None: "cannot be judged"}[sc["holds"]]
    first = doc["config"].get("first_swings_after_change", 5)
    return "\n\n".join([
        f"Every leg is modified after a warm-up walk on the unmodified leg (adaptation on), and the walk is "
        f"scored from the first swing after the change: nothing of the modified leg was seen before. "
        f"Criteria as above (recall >= {100 * c['min_recall']:g} %, premature stops <= "
        f"{c['max_premature_per_100_swings']:g} per 100 swings, median latency <= {c['max_median_latency_ticks']:g} "
        f"ticks) over all swings; the first {first} swings of each leg after the change and the later ones are shown "
        f"apart. Spikes: one-tick reading spikes in what the estimator is fed "
        f"({doc['config'].get('spike_rate_per_leg_tick', 'n/a')} per leg-tick, "
        f"{'-'.join(str(t) for t in doc['config'].get('spike_ticks', []))} AX-12 ticks either way, a random joint). "
        f"Holes: swings still descending when the nominal foothold was commanded (the ground lower than "
        f"expected), and the premature stops among them.",
        md_table(["modification", "estimator", "recall", "premature / 100 swings", "median latency [ticks]",
                  f"first {first} swings", "later swings", "premature in holes", "spikes", "verdict"], rows),
        f"The claim ({sc['means']}) {verdict}."
        + (f" It holds on {', '.join(sc['holds_on'])}." if sc["holds_on"] else "")
        + (f" It fails on {', '.join(sc['fails_on'])}." if sc["fails_on"] else ""),
    ])


def _results_md(doc: dict) -> str:
    rows = []
    for s in doc["scenarios"]:
        for kind, variant in _series(doc):
            r = _row(doc, s["id"], kind, variant)
            if r is None:
                continue
            if r["status"] != "ok":
                if variant in ADAPTIVE_VARIANTS:
                    continue
                rows.append([s["id"], _name(doc, kind, variant)] + ["n/a"] * 8)
                continue
            lat = r["latency_ticks"]
            rows.append([s["id"], _name(doc, kind, variant), r["swings"], r["touchdowns"], _pct(r["recall"]),
                         f"{fmt(lat['median'], 3)} / {fmt(lat['p90'], 3)}", fmt(r["premature_per_100_swings"], 3),
                         f"{r['late_5mm']} ({fmt(r['late_5mm_per_100_touchdowns'], 3)})",
                         fmt(r.get("free_run_crmse"), 3), "yes" if r.get("fell") else "no"])
        # estimators that do not adapt, on the modifications: say so once per scenario
        if s["group"] == "modification":
            na = [k for k, e in doc["estimators"].items() if not e["adapts"]]
            if na:
                rows.append([s["id"], "adapted: " + ", ".join(na)] + ["n/a (no online adaptation)"] + [""] * 7)
    return md_table(["scenario", "estimator", "swings", "touchdowns", "recall", "latency median / p90 [ticks]",
                     "premature / 100 swings", "late > 5 mm (/ 100 touchdowns)", "free-run cRMSE [rad]", "fell"], rows)


def _estimators_md(doc: dict) -> str:
    rows = []
    for kind, e in doc["estimators"].items():
        p = e["prediction_us_per_leg"]
        cache = "n/a" if e.get("model_file") is None else ("model dir" if e.get("from_cache") else
                                                          f"trained here, {fmt(e.get('train_seconds'), 3)} s")
        rows.append([kind, e["label"], e.get("trained_on") or "not trained", cache, "yes" if e["adapts"] else "no",
                     fmt(p["median_of_walks"], 3), fmt(p["mean"], 3), p["walks"], p["calls"]])
    return md_table(["kind", "estimator", "trained on", "model", "adapts online", "prediction us / leg (median of walks)",
                     "mean", "walks", "calls"], rows)


def _trials_md(doc: dict) -> str:
    rows = []
    for kind, variant in _series(doc):
        r = _row(doc, "trials", kind, variant)
        if r is None or r["status"] != "ok":
            continue
        cells = []
        for t, d in r["trials"].items():
            cells.append(d["kind"] + (f" ({d['latency']})" if d["latency"] is not None else
                                      f" (row {d['first_flag_row']})" if d["first_flag_row"] is not None else ""))
        rows.append([_name(doc, kind, variant)] + cells)
    if not rows:
        return ""
    names = list(_row(doc, "trials", *_series(doc)[0])["trials"])
    return md_table(["estimator"] + names, rows)


def render(doc: dict, figures_dir: str | None, report_path: str | None, command: str) -> str:
    m = doc["machine"]
    cfg = doc["config"]
    walks = sorted({(s["id"], tuple(s["seeds"])) for s in doc["scenarios"] if s["group"] != "trials"})
    runs = sum(len(seeds) for _, seeds in walks)
    link = {stem: _figure_link(stem, figures_dir, report_path) for stem in FIGURES}
    return "\n\n".join([
        "# Contact benchmark: every estimator on the same scenarios",
        f"*Generated by `{command}` on {doc['created_utc']} in {doc['wall_seconds']:.0f} s "
        f"({'quick subset' if doc['quick'] else 'full benchmark'}); {m['cpus']} CPUs, load average "
        f"{m['load_avg_start'][0]:g} at the start and {m['load_avg_end'][0]:g} at the end (the machine is shared; "
        f"prediction times are under that load). One run per scenario and terrain seed ({runs} scored walks per "
        f"estimator and variant, {cfg['walk_distance_m']:g} m each); rough terrain pools "
        f"{len(next((s['seeds'] for s in doc['scenarios'] if s['id'] == 'rough'), []))} terrain seeds.*",
        "## The claim: every leg modification, trained on the unmodified leg only",
        _must_show_md(doc),
        "## After a sudden change, and with reading spikes",
        _sudden_change_md(doc),
        "## Estimators",
        _estimators_md(doc),
        "## Results per scenario",
        "Recall: touchdowns detected within 3 ticks of the first tick that can show the contact. Latency: "
        "ticks from that tick to the detection (detected and late touchdowns). Premature: the leg stopped "
        "before its foot touched anything. Late > 5 mm: the commanded foot travelled more than 5 mm from "
        "where it was commanded when the contact began. Free-run cRMSE: the model run on the goals of free "
        "motion of that leg (restarted from the measurement every 100 ticks). Trials: the seed's T1-T6, "
        "one swing each, checked all along the circle.",
        _results_md(doc),
        "Trial outcomes (latency in ticks; for a premature stop, the row of the first flag):",
        _trials_md(doc),
        link[FIGURES[0]],
        link[FIGURES[1]],
        SCENARIOS_AND_SCHEMA,
    ]) + "\n"


SCENARIOS_AND_SCHEMA = """## What the benchmark runs

`scarab experiment contact-benchmark --json PATH --plots DIR [--report FILE] [--quick]
[--estimators KIND ...] [--cache DIR]`

* **Estimators**: `threshold` (fixed per-joint thresholds), `dynamic` (the seed's analytic
  baseline, Table 1/2 parameters), the seed's one-step regressors `linear`, `poly`, `relu`
  (history 5), and our `oe` (free-run output-error model, CUSUM decision, online adaptation).
  Every learned one is trained on vanilla data only: the training half of the Table 3 vanilla
  dataset of LF (and, for `oe`, swings in the air of the unmodified LF on the block, where it
  calibrates its decision). One LF model serves all six legs. Trained models are kept in the
  model directory (default: `contact-benchmark-models` in the dataset cache), named by a hash
  of their data, settings and training code, so a re-run reuses them and a code change retrains.
* **Trials**: the seed's T1-T6 (5.9, Table 6) on the block: one swing each, checked from the
  first row, the estimator deciding with its own rule (not the seed's 0.044 rad sum).
* **Terrains**: tripod gait, triangular swings, adaptive mode, on flat, steps (3 cm) and rough
  terrain (several terrain seeds, pooled).
* **Modifications**: each Table 3 modification (halved(t), weight(t), weight(f), loosen(t),
  rubber(t), rubber(f), rubber(f,t); magnitudes in `lab/datasets.py`) applied to every
  leg, walking rough terrain; variant `vanilla` (adaptation off) and `adapted` (adaptation on
  through a warm-up walk on other rough ground, then on through the scored walk), `n/a` for
  estimators without online adaptation. For estimators that adapt, also `changed`: per terrain
  seed a fresh estimator walks the warm-up on the unmodified leg, then every leg is modified
  and the walk is scored from the first swing after the change (the first five swings of each
  leg reported apart); and `spikes`: the same with one-tick reading spikes added to the
  positions the estimator is fed (not the gait's), counted as false touchdowns when a leg stops
  before its foot touched anything.
* `--quick`: the small profile's datasets, T1 and T4, one short rough walk and weight(t); for the
  test suite (numbers not meaningful).
* **Holes**: on rough ground a foot often descends past the nominal foothold (the ground lower
  than expected); every result counts those swings and the premature stops among them
  (`past_nominal`).

## JSON `scarab-contact-benchmark/1`

| field | meaning |
|---|---|
| `schema`, `quick`, `created_utc`, `wall_seconds` | identity of the run |
| `machine` | `cpus`, `load_avg_start`, `load_avg_end` (1/5/15 min), `python`, `platform` |
| `config` | walk and warm-up distance, free-run horizon, `within_ticks` (3), `late_push_mm` (5), gait, swing, which legs are modified, `first_swings_after_change` (5), `spike_rate_per_leg_tick`, `spike_ticks` [lo, hi] |
| `estimators.KIND` | `label`, `adapts`, `trained_on`, `settings`, `training_code_sha256` (the trainer and model code it came from), `model_file`, `from_cache`, `train_seconds`, `prediction_us_per_leg` {`mean`, `median_of_walks`, `walks`, `calls`}: time of one `update` call (one leg, one tick) measured in the walks |
| `scenarios[]` | `id` (`trials`, `flat`, `steps`, `rough`, `mod:NAME`), `group` (trials / terrain / modification), `title`, `terrain`, `seeds`, `effects` (effect strings of the [vocabulary](architecture.md#effect-vocabulary)), `free_motion` (the log of the cRMSE) |
| `results[]` | one per scenario, estimator and `variant` (`vanilla` / `adapted` / `changed` / `spikes`); `status` `ok` or `n/a`; `swings`, `touchdowns`, `detected`, `late`, `missed`, `premature`, `no_ground`, `recall`, `premature_per_100_swings`, `latency_ticks` {`median`, `p90`, `max`}, `latencies` (every detection), `late_5mm`, `late_5mm_per_100_touchdowns`, `push_mm` {`median`, `p90`, `max`} (commanded foot travel past first contact), `past_nominal` {`swings`, `premature`} (descents past the nominal foothold, into a hole), `free_run_crmse` (rad), `prediction_us_per_leg`, `walks` [{`seed`, `distance_m`, `fell`, `walk_seconds`}], `fell`; trials: `trials` {T: {`kind`, `latency`, `first_contact_row`, `first_flag_row`, `push_mm`}}; adapted: `warmup`, `adaptation_updates` {`after_warmup`, `at_end`}; changed and spikes: `warmup` (on the unmodified leg), `after_change` {`first_swings`, `first`, `later`} (the same metrics over each leg's first five swings after the change and over the later ones); spikes: `spikes` {`rate_per_leg_tick`, `ticks`, `injected`, `during_descent`} |
| `must_show` | `criteria`, `rows` (oe vanilla and adapted and linear on each modification, with `meets` {`recall`, `premature`, `median_latency`, `all`}), `summary` {"KIND (VARIANT)": {`modifications`, `meeting_all`, `meets_all_on`}}, `holds` (on every modification), `holds_on` / `fails_on` (modifications where an oe variant meets all three and linear does not / the rest); `sudden_change` {`means`, `rows` (oe changed and spikes on each modification: the metrics, `meets`, `first` / `later` with their own `meets`, `past_nominal`, `spikes`), `holds`, `holds_on`, `fails_on`} |
"""


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_outputs(figs: dict[str, bytes], document: str | None, plots_dir: str | None,
                  report_path: str | None) -> None:
    if plots_dir:
        d = Path(plots_dir)
        d.mkdir(parents=True, exist_ok=True)
        for stem, data in figs.items():
            _atomic_write(d / f"{stem}.png", data)
    if report_path and document is not None:
        _atomic_write(Path(report_path), document.encode())
