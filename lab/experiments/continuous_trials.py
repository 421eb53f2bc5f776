"""Contact trials on continuous trajectories, per reality: `oe` trained on free motion only,
then `scarab detect`'s continuous mode on T1-T6-style trials made in the same world.

Per reality (ours, or a generated one, `lab.realities.families`): collect a random-targets
free-motion log, train oe on it alone (levels from held-out windows of that log: nothing from
our world), collect the trials (the seed's 10 cm foot circle, section 5.9, run CIRCLES times
without a stop: free, through foot plates at three heights, with a bar on the femur's way;
and the deployment triangle over a plate), detect on each as one long trajectory and score
every contact episode (`lab.experiments.replay.episodes`, `free_rows_flagged`).
Measurements and why each choice: docs/design/oe-estimator.md, "Continuous mode".

    scarab realities detect [--realities R ...] [--no-ours] --json PATH [--markdown PATH]
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gait.collection import circle_path, circle_start, trial_behaviour
from gait.kinematics import robot_kinematics
from gait.robot import JOINT_NAMES, LEG_NAMES, load_robot
from hal.emulator.world import World, standing_pose
from lab.datasets import (
    CIRCLE_CENTER, CIRCLE_DIAMETER, CIRCLE_TICKS, FEMUR_OBSTACLE_ONSET, PERIOD, BlockFixture, DatasetSpec,
    build, femur_obstacle, foot_obstacle, record_on_block, write_dataset,
)
from lab.logio import JointLog

SCHEMA = "scarab-realities-detect/1"
OURS = "ours"
LEG = "LF"
CIRCLES = 3  # circles per trial without a stop: each meets the obstacle once, and leaves it
TRIANGLE_CYCLES = 3
TRIANGLE_PLATE = 0.02  # m above the triangle's stance edge
FREE_TARGETS = 600  # random targets of the free-motion log (~20k rows, ~3 min of motion)
FREE_SEED = 1
WITHIN = 3  # ticks: the must-show's latency bound
MAX_FREE_FLAGGED = 0.02  # of the free rows: the must-show's false-alarm bound


@dataclass(frozen=True)
class Trial:
    name: str
    shape: str  # circle | triangle
    obstacle: str  # "" | foot:H | femur:T5 | femur:T6 (lab.datasets.DatasetSpec)
    description: str


TRIALS = (
    Trial("T1", "circle", "", "free circle"),
    Trial("T2", "circle", "foot:0.075", "foot plate met 7.5 cm above the lowest point"),
    Trial("T3", "circle", "foot:0.045", "foot plate met 4.5 cm above the lowest point"),
    Trial("T4", "circle", "foot:0.015", "foot plate met 1.5 cm above the lowest point"),
    Trial("T5", "circle", "femur:T5", "bar on the femur's way, mid-ascent"),
    Trial("T6", "circle", "femur:T6", "bar on the femur's way, near the end of the circle"),
    Trial("tri+2cm", "triangle", f"foot:{TRIANGLE_PLATE:g}", "deployment triangle, plate 2 cm above the stance edge"),
)


def trial_setup(trial: Trial, robot, leg: str = LEG, circles: int = CIRCLES, cycles: int = TRIANGLE_CYCLES):
    """(behaviour, fixture) of a trial: the path repeated without a stop, the obstacle of the
    single-loop trial (the same geometry every loop meets)."""
    if trial.shape == "triangle":
        return build(DatasetSpec(trial.name, behaviour="triangle", leg=leg, cycles=cycles, obstacle=trial.obstacle), robot)
    kin = robot_kinematics(robot)[LEG_NAMES.index(leg)]
    one = circle_path(CIRCLE_CENTER, CIRCLE_DIAMETER, CIRCLE_TICKS)
    beh = trial_behaviour(robot, leg, circle_start(CIRCLE_CENTER, CIRCLE_DIAMETER), np.concatenate([one] * circles),
                          standing_pose(robot), from_hold=False)
    boxes = []
    if trial.obstacle.startswith("foot:"):
        boxes.append(foot_obstacle(kin, one, float(trial.obstacle[5:]), robot.foot_radius))
    elif trial.obstacle.startswith("femur:"):
        onset = FEMUR_OBSTACLE_ONSET[trial.obstacle[6:]]
        boxes.append(femur_obstacle(kin, one, onset - 1, min(onset + 20, len(one) - 3)))
    return beh, BlockFixture(tuple(boxes))


def collect_trial(trial: Trial, world=None, leg: str = LEG, **kw) -> JointLog:
    """Run a trial in the world on the block (ours, or `world`: a `Reality`), recorded as
    `lab.datasets.collect` records (row k: the goal sent in tick k, the position read at its
    start, whether the leg touched anything in tick k-1)."""
    robot = load_robot() if world is None else world.robot
    beh, fixture = trial_setup(trial, robot, leg, **kw)
    w = World(robot, terrain=fixture, block=True, variant=None if world is None else world.variant)
    set_q, meas_q, contact = record_on_block(w, beh)
    rows = len(set_q)
    meta = {"period": repr(PERIOD), "source": f"continuous trial {trial.name}: {trial.description}",
            "dataset": trial.name, "leg": leg, "obstacle": trial.obstacle or "none",
            "reality": OURS if world is None else world.name}
    return JointLog(meta, np.arange(rows) * PERIOD, np.full(rows, leg, dtype="<U2"), JOINT_NAMES,
                    set_q, meas_q, contact)


# --- the run -------------------------------------------------------------------------------------


def free_spec() -> DatasetSpec:
    """The free-motion log: random targets at the trials' foot speed (the circle moves the foot
    ~3 mm a tick). Why: the free run is asked about the speeds it was fitted on; at the default
    0.4 mm a tick the free circle's residual is several times the free levels."""
    return DatasetSpec("free-3mm", targets=FREE_TARGETS, interp="3mm", seed=FREE_SEED,
                       description="random targets at 3 mm a tick, free motion")


def _scarab(argv: list[str]) -> int:
    """One `scarab` command, in this process, its summary line on stdout kept quiet."""
    import contextlib
    import io

    from lab.cli.toolbox import main

    with contextlib.redirect_stdout(io.StringIO()):
        return main([str(a) for a in argv])


def trial_row(trial: Trial, detect_doc: dict) -> dict:
    """One trial's line of the report, from its scarab-detect/1 result."""
    leg = detect_doc["legs"][0]
    eps = leg["episodes"] or []
    lat = [e["latency"] for e in eps if e["latency"] is not None]
    rel = [e["release"] for e in eps if e["release"] is not None]
    fr = leg["free_rows_flagged"]
    sc = leg["score"]
    within = sum(1 for v in lat if v <= WITHIN)
    # the flag dropping and coming back inside an episode (released while still pressed lightly)
    drops = sum(max(0, sum(1 for a, b in leg["flag_runs"] if a <= e["rows"][1] and b >= e["rows"][0]) - 1)
                for e in eps)
    return {
        "trial": trial.name, "description": trial.description, "obstacle": trial.obstacle,
        "rows": leg["rows"], "episodes": len(eps), "found": len(lat), "found_within": within,
        "latency_median": float(np.median(lat)) if lat else None, "latency_max": max(lat) if lat else None,
        "release_median": float(np.median(rel)) if rel else None, "release_max": max(rel) if rel else None,
        "free_rows": fr["free_rows"], "free_flagged": fr["flagged"], "free_flagged_fraction": fr["fraction"],
        "false_alarms": sc["false_alarms"],
        "flagged_beyond_grace": (sc["false_alarm_rows"] / sc["contact_free_rows"]) if sc["contact_free_rows"] else None,
        "sustained_recall": sc["sustained_recall"], "drops": drops,
        "meets": within == len(eps) and (fr["fraction"] or 0.0) <= MAX_FREE_FLAGGED,
    }


def run_reality(world, root: str | Path, trials=TRIALS, say=None, free: DatasetSpec | None = None) -> dict:
    """One reality (None: ours): free log (`free`, default `free_spec()`), `scarab train --kind
    oe --air-swings 0` on it, the trials, `scarab detect` on each; logs, model and detect results
    kept under `root`."""
    from lab.datasets import DatasetCache

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    name = OURS if world is None else world.name
    cache = DatasetCache(root=root / "datasets", world=world)
    spec = free or free_spec()
    cache.ensure([spec])
    free_path = cache.path(spec)
    model = root / "free.oe"
    if say:
        say(f"{name}: training oe on {free_path.name} (--air-swings 0)")
    if _scarab(["train", free_path, "--kind", "oe", "--air-swings", "0", "-o", model,
                "--json", root / "train.json"]) != 0:
        raise RuntimeError(f"{name}: scarab train failed")
    rows = []
    for trial in trials:
        path = root / f"{trial.name}.csv"
        if not path.is_file():
            write_dataset(path, collect_trial(trial, world))
        out = root / f"{trial.name}.detect.json"
        if _scarab(["detect", path, "--estimator", f"oe:{model}", "--json", out]) != 0:
            raise RuntimeError(f"{name}: scarab detect {path} failed")
        rows.append(trial_row(trial, _read_json(out)))
        if say:
            r = rows[-1]
            say(f"{name} {trial.name}: {r['found_within']}/{r['episodes']} within {WITHIN} ticks, "
                f"free rows flagged {100 * (r['free_flagged_fraction'] or 0):.1f} %")
    train = _read_json(root / "train.json")
    return {"reality": {"name": name, **({} if world is None else world.as_dict())},
            "free_log": {"rows": int(train["rows"]), "spec": spec.name},
            "levels": train["decision"], "trials": rows,
            "meets": all(r["meets"] for r in rows), "seconds": time.monotonic() - t0}


def _read_json(path: Path) -> dict:
    import json

    return json.loads(Path(path).read_text())


def run(realities, root: str | Path, *, include_ours: bool = True, trials=TRIALS, say=None, on_reality=None,
        free: DatasetSpec | None = None) -> dict:
    """The scarab-realities-detect/1 document over our world (unless not `include_ours`) and
    each of `realities`; `on_reality(doc so far)` after each."""
    worlds = ([(OURS, None)] if include_ours else []) + [(r.name, r) for r in realities]
    t0 = time.monotonic()
    out = []
    for name, world in worlds:
        out.append(run_reality(world, Path(root) / name.replace("#", "_"), trials, say, free))
        if on_reality is not None:
            on_reality(_document(out, t0, complete=False))
    return _document(out, t0, complete=True)


def _document(out: list, t0: float, complete: bool) -> dict:
    return {"schema": SCHEMA, "within_ticks": WITHIN, "max_free_flagged": MAX_FREE_FLAGGED,
            "circles": CIRCLES, "triangle_cycles": TRIANGLE_CYCLES, "complete": complete,
            "seconds": time.monotonic() - t0, "realities": out}


def markdown_table(doc: dict) -> str:
    def num(v, fmt="{:g}"):
        return "-" if v is None else fmt.format(v)

    lines = ["| reality | trial | episodes | found within 3 ticks | latency median / max | release median / max "
             "| free rows flagged | beyond grace | drops | contact rows flagged | meets |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam in doc["realities"]:
        for r in fam["trials"]:
            lines.append(
                f"| {fam['reality']['name']} | {r['trial']} ({r['description']}) | {r['episodes']} | "
                f"{r['found_within']} / {r['episodes']} | {num(r['latency_median'])} / {num(r['latency_max'])} | "
                f"{num(r['release_median'])} / {num(r['release_max'])} | "
                f"{r['free_flagged']} / {r['free_rows']} ({num(100 * (r['free_flagged_fraction'] or 0), '{:.1f}')} %) | "
                f"{num(None if r['flagged_beyond_grace'] is None else 100 * r['flagged_beyond_grace'], '{:.1f}')} % | "
                f"{r['drops']} | {num(None if r['sustained_recall'] is None else 100 * r['sustained_recall'], '{:.0f}')} % | "
                f"{'yes' if r['meets'] else 'no'} |")
    return "\n".join(lines) + "\n"
