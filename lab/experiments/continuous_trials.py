"""Contact trials on continuous trajectories, per reality: `oe` trained on free motion only,
then `scarab detect`'s continuous mode on T1-T6-style trials made in the same world.

Per reality (ours, or a generated one, `lab.realities.families`): collect a random-targets
free-motion log, train oe on it alone (levels from held-out windows of that log: nothing from
our world), collect the trials (the seed's 10 cm foot circle, section 5.9, run CIRCLES times
without a stop: free, through foot plates at three heights, with a bar on the femur's way;
and the deployment triangle over a plate), detect on each as one long trajectory and score
every contact episode (`lab.experiments.replay.episodes`, `free_rows_flagged`).

With a walk (`walk` metres), per reality also a walking robot's all-leg log: the gait's swing on
the block made in that world (the `triangle` dataset, as `scarab collect --dataset triangle`),
oe trained on it alone (`--air-swings 0`), the robot walking WALK_TERRAINS with the adaptive
tripod gait in that world (its touchdowns decided by that model, or by the shipped one if the
robot does not complete the walk with it: the result says which), and `scarab detect` with the
reality-trained model on every leg (`lab.experiments.walking_trials`).
Measurements and why each choice: docs/design/oe-estimator.md, "Continuous mode" and "A walking
robot's log in every test reality".

    scarab realities detect [--realities R ...] [--no-ours] [--walk METRES] --json PATH [--markdown PATH]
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
from scarabd.cliutil import write_json_atomic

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
# The walking log. Why the triangle: the decision levels are set on the training log's own free
# motion, and the gait's swing is what the walk's free rows are; random targets at 3 mm a tick
# give levels 4-18x wider, and no stance is found within 3 rows (docs/detect.md).
WALK_DATASET = "triangle"  # lab.datasets.catalogue(): the deployment triangle at the gait's speed
WALK_TERRAINS = ("flat", "rough")
WALK_SEED = 0  # terrain seed
WALK_GAIT = "tripod"
SHIPPED = "recommended"  # the gait's estimator when the robot cannot walk on the reality-trained one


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


def run_reality(world, root: str | Path, trials=TRIALS, say=None, free: DatasetSpec | None = None,
                walk: float = 0.0, terrains=WALK_TERRAINS, walk_train: DatasetSpec | None = None) -> dict:
    """One reality (None: ours): free log (`free`, default `free_spec()`), `scarab train --kind
    oe --air-swings 0` on it, the trials, `scarab detect` on each; with `walk` > 0, the walking
    logs (`run_walks`, trained on `walk_train`); logs, models and detect results kept under `root`. No trials: no free
    log either (`levels`, `meets` null)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    name = OURS if world is None else world.name
    out = {"reality": {"name": name, **({} if world is None else world.as_dict())}}
    if trials:
        out.update(_run_trials(world, root, name, trials, say, free))
    else:
        out.update({"free_log": None, "levels": None, "trials": [], "meets": None})
    if walk > 0:
        out["walk"] = run_walks(world, root, walk, terrains, say, walk_train)
    out["seconds"] = time.monotonic() - t0
    return out


def _run_trials(world, root: Path, name: str, trials, say, free: DatasetSpec | None) -> dict:
    from lab.datasets import DatasetCache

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
    return {"free_log": {"rows": int(train["rows"]), "spec": spec.name},
            "levels": train["decision"], "trials": rows,
            "meets": all(r["meets"] for r in rows)}


# --- the walking log --------------------------------------------------------------------------------


def run_walks(world, root: str | Path, distance: float, terrains=WALK_TERRAINS, say=None,
              train_spec: DatasetSpec | None = None) -> dict:
    """The walking part of one reality (None: ours): the training log (`train_spec`, default the
    catalogue's WALK_DATASET) made on the block in that world, `scarab train --kind oe
    --air-swings 0` on it alone, a walk of `distance` m per terrain in that world, `scarab detect`
    on each with that model; per walk the per-leg `walk_summary` and the late stances."""
    from lab.datasets import DatasetCache, catalogue

    root = Path(root)
    name = OURS if world is None else world.name
    spec = train_spec or catalogue()[WALK_DATASET]
    cache = DatasetCache(root=root / "datasets", world=world)
    cache.ensure([spec])
    train_path = cache.path(spec)
    model = root / f"{spec.name}.oe"
    if say:
        say(f"{name}: training oe on {train_path.name} (--air-swings 0) for the walks")
    if _scarab(["train", train_path, "--kind", "oe", "--air-swings", "0", "-o", model,
                "--json", root / f"{spec.name}.train.json"]) != 0:
        raise RuntimeError(f"{name}: scarab train {train_path} failed")
    train = _read_json(root / f"{spec.name}.train.json")
    walks = [walk_row(world, root, model, distance, terrain, say) for terrain in terrains]
    return {"training": {"dataset": spec.name, "rows": int(train["rows"]), "levels": train["decision"]},
            "model": model.name, "distance_m": distance, "gait": WALK_GAIT, "seed": WALK_SEED, "walks": walks}


def walk_row(world, root: Path, model: Path, distance: float, terrain: str, say=None) -> dict:
    """One walk in the world and `scarab detect` on it with `model`. The gait decides touchdowns
    with `model` (as on a robot calibrated with its own swings); if the robot does not complete
    the walk with it, with the shipped model (`gait_estimator` says which, `trained_walk_failed`
    why). A walk that fails with both is reported (`failed`), not raised. A walk kept under `root`
    is reused only if it was made with the same model (its arrays: the gait's decisions depend on
    them; the file's date and timings do not matter)."""
    from lab.experiments.walking_trials import late_stances, walk_summary

    name = OURS if world is None else world.name
    stem = f"walk-{terrain}-{distance:g}m"
    log_path, info_path, out = (root / f"{stem}{ext}" for ext in (".csv", ".walk.json", ".detect.json"))
    sha = _model_sha256(model)
    kept = _read_json(info_path) if info_path.is_file() else {}
    if not (kept.get("model_sha256") == sha and (kept.get("failed") is not None or log_path.is_file())):
        if say:
            say(f"{name}: walking {distance:g} m ({terrain}, {WALK_GAIT})")
        write_json_atomic(info_path, {**_walk(world, model, distance, terrain, log_path), "model_sha256": sha})
    info = _read_json(info_path)
    row = {"terrain": terrain, **info, "legs": None, "late": None}
    if info["failed"] is not None:
        if say:
            say(f"{name} walk {terrain}: {info['failed']}")
        return row
    if _scarab(["detect", log_path, "--estimator", f"oe:{model}", "--json", out]) != 0:
        raise RuntimeError(f"{name}: scarab detect {log_path} failed")
    doc = _read_json(out)
    row["legs"], row["late"] = walk_summary(doc), late_stances(doc)
    if say:
        a = row["legs"]["all"]
        say(f"{name} walk {terrain}: {a['found_within']}/{a['stances']} stances within {WITHIN} rows, "
            f"free rows flagged {100 * (a['free_flagged'] or 0):.1f} % (gait: {info['gait_estimator']})")
    return row


def _walk(world, model: Path, distance: float, terrain: str, path: Path) -> dict:
    from estimator.registry import make_estimator
    from lab.experiments.walking_trials import WalkFailed, walk_log

    robot = load_robot()  # what the controller is told; the world is the reality's
    kw = dict(distance=distance, terrain=terrain, seed=WALK_SEED, gait=WALK_GAIT,
              world_robot=None if world is None else world.robot, variant=None if world is None else world.variant)
    info = {"gait_estimator": "reality-trained", "trained_walk_failed": None, "failed": None}
    try:
        log = walk_log(robot, make_estimator(f"oe:{model}", robot), **kw)
    except WalkFailed as exc:
        info.update(gait_estimator="shipped", trained_walk_failed=str(exc))
        try:
            log = walk_log(robot, make_estimator(SHIPPED, robot), **kw)
        except WalkFailed as exc2:
            info["failed"] = f"the walk failed with either model: {exc}; shipped: {exc2}"
            return {**info, "walked_m": None, "ticks": None}
    write_dataset(path, log)
    return {**info, "walked_m": float(log.meta["walk_m"]), "ticks": len(log) // len(LEG_NAMES)}


def _model_sha256(path: Path) -> str:
    import hashlib

    from estimator.model_store import load_model

    h = hashlib.sha256()
    for name, a in sorted(load_model(path).arrays.items()):
        h.update(name.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read_json(path: Path) -> dict:
    import json

    return json.loads(Path(path).read_text())


def run(realities, root: str | Path, *, include_ours: bool = True, trials=TRIALS, say=None, on_reality=None,
        free: DatasetSpec | None = None, walk: float = 0.0, terrains=WALK_TERRAINS,
        walk_train: DatasetSpec | None = None) -> dict:
    """The scarab-realities-detect/1 document over our world (unless not `include_ours`) and
    each of `realities`, with the walking logs if `walk` > 0 m; `on_reality(doc so far)` after each."""
    worlds = ([(OURS, None)] if include_ours else []) + [(r.name, r) for r in realities]
    t0 = time.monotonic()
    out = []
    for name, world in worlds:
        folder = Path(root) / name.replace("#", "_")
        out.append(run_reality(world, folder, trials, say, free, walk, terrains, walk_train))
        if on_reality is not None:
            on_reality(_document(out, t0, complete=False, walk=walk))
    return _document(out, t0, complete=True, walk=walk)


def _document(out: list, t0: float, complete: bool, walk: float = 0.0) -> dict:
    return {"schema": SCHEMA, "within_ticks": WITHIN, "max_free_flagged": MAX_FREE_FLAGGED,
            "circles": CIRCLES, "triangle_cycles": TRIANGLE_CYCLES, "walk_m": walk, "complete": complete,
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
    walks = walk_table(doc)
    return "\n".join(lines) + "\n" + ("\n" + walks if walks else "")


def walk_table(doc: dict) -> str:
    """The walking logs, a row per reality, walk and leg (and all legs); empty without walks."""
    fams = [f for f in doc["realities"] if f.get("walk")]
    if not fams:
        return ""
    mm = lambda d: "-" if d["median"] is None else f"{d['median']:g} / {d['max']}"  # noqa: E731
    lines = ["| reality | walk | gait's estimator | leg | stances | found within 3 rows | latency median / max "
             "| release median / max | free rows flagged |",
             "|---|---|---|---|---|---|---|---|---|"]
    for fam in fams:
        w = fam["walk"]
        for r in w["walks"]:
            head = f"| {fam['reality']['name']} | {r['terrain']} {w['distance_m']:g} m"
            if r["failed"] is not None:
                lines.append(f"{head} | - | - | - | - | - | - | {r['failed']} |")
                continue
            for leg, s in r["legs"].items():
                ff = "-" if s["free_flagged"] is None else f"{100 * s['free_flagged']:.1f} % of {s['free_rows']}"
                lines.append(f"{head} | {r['gait_estimator']} | {leg} | {s['stances']} | {s['found_within']} | "
                             f"{mm(s['latency'])} | {mm(s['release'])} | {ff} |")
    return "\n".join(lines) + "\n"
