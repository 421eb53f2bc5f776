"""The seed thesis's chapter 5 experiments, one module per group, run by `scarab experiment`.

    catalogue    datasets        5.3 Table 3
    meta         history hidden  5.4 Fig. 13-14
    benchmarks   precision generalization training-size timing   5.5-5.8 Table 4-5, Fig. 15-18
    contact      contact deployment   5.9-5.10 Table 6, Fig. 19-21
    velocity     velocity interpolation   5.11, 5.11.1 Fig. 23-25
    structure    structure probes   5.11.2-5.11.3 Fig. 26-32
    replay       running an estimator over a log and scoring it (also `scarab detect`)
    report, headline   the markdown report

Each experiment is `run_<name>(ctx) -> ExperimentResult` (pure apart from the dataset cache);
`report.write_outputs` writes the JSON, PNGs and markdown.
"""
from __future__ import annotations

import importlib

# name -> (module, function, one-line description); the order of `scarab experiment all`
_EXPERIMENTS = {
    "datasets": ("catalogue", "run_datasets", "5.3 Table 3: the datasets and what each modification changes"),
    "history": ("meta", "run_history", "5.4.1 Fig. 13: history size"),
    "hidden": ("meta", "run_hidden", "5.4.2 Fig. 14: ReLU hidden layer size"),
    "precision": ("benchmarks", "run_precision", "5.5 Table 4, Fig. 15: one-step (and free-run) precision"),
    "generalization": ("benchmarks", "run_generalization", "5.6 Fig. 16: modified legs"),
    "training-size": ("benchmarks", "run_training_size", "5.7 Fig. 17: size of the training set"),
    "timing": ("benchmarks", "run_timing", "5.8 Fig. 18, Table 5: training and prediction time"),
    "contact": ("contact", "run_contact", "5.9 Table 6, Fig. 19-21: contact trials T1-T6"),
    "velocity": ("velocity", "run_velocity", "5.11 Fig. 23-24: joint velocity profiles"),
    "interpolation": ("velocity", "run_interpolation", "5.11.1 Fig. 25: interpolation step"),
    "structure": ("structure", "run_structure", "5.11.2 Fig. 26-29: regressor structure"),
    "probes": ("structure", "run_probes", "5.11.3 Fig. 30-32: measured-only, set-only, artificial collision"),
    "deployment": ("contact", "run_deployment", "5.10: deployment on the triangle and in walking"),
}


def names() -> list[str]:
    return list(_EXPERIMENTS)


def describe(name: str) -> str:
    return _EXPERIMENTS[name][2]


def run_one(name: str, ctx):
    module, func, _ = _EXPERIMENTS[name]
    return getattr(importlib.import_module(f"lab.experiments.{module}"), func)(ctx)


def run(chosen: list[str], ctx) -> list:
    results = []
    for i, name in enumerate(chosen, 1):
        ctx.say(f"experiment {i}/{len(chosen)}: {name} ...")
        r = run_one(name, ctx)
        ctx.say(f"experiment {name}: done in {r.seconds:.0f} s")
        results.append(r)
    return results
