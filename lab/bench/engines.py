"""`scarab bench engines`: the gap diagnosis's withheld-effect suite (lab/gap/withheld.py) under
each physics engine, one Python interpreter per engine, and the verdicts side by side.

Each engine is the MuJoCo of one interpreter: this one's, and the venv of every `--python`
(scripts/engine_venv.sh makes one: the pinned package set with another MuJoCo, the project not
installed). Every interpreter runs this checkout's code (PYTHONPATH), so only the engine
differs. Per engine, in turn (one suite at a time: each is one busy core for minutes), the suite
makes its own logs and reference in a fresh folder and diagnoses them; recorded are its
versions, every case's verdict, its summary and the issue-7 criteria of
tests/lab/test_gap_withheld.py on it, wall and CPU time and the load average around it. Then
the comparison: per case, whether the engines agree (status and named effects) and how far
apart their logs are (the same commands, so any difference is the physics), measured on the
logs, never assumed.

    .venv/bin/scarab bench engines --python /tmp/venv-mj4/bin/python --json engines.json --markdown engines.md
"""
from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

SCHEMA = "scarab-bench-engines/1"
ROOT = Path(__file__).resolve().parents[2]  # the checkout every engine runs
# The slow test's seed and draw (tests/lab/test_gap_withheld.py: one of every effect), plus two pairs.
SEED, DRAWS, PAIRS = 20261212, 1, 2
# Issue 7's accuracy criteria, as tests/lab/test_gap_withheld.py asserts them on the single
# effects: top-1 right in >= 90 % of the logs with a gap worth explaining, `none` below it,
# held-out shrink >= 70 % whenever top-1 is right, the backlash draw right (at >= 70 %),
# vanilla against vanilla `none`.
MIN_VISIBLE_TOP1 = 0.9
MIN_SHRINK_WHEN_RIGHT = 0.7

_PROBE = """import json, platform, sys
import mujoco, numpy, scipy, lab
print(json.dumps({"mujoco": mujoco.__version__, "numpy": numpy.__version__, "scipy": scipy.__version__,
                  "python": platform.python_version(), "executable": sys.executable,
                  "source": str(__import__("pathlib").Path(lab.__file__).resolve().parents[1])}))
"""


class EngineError(Exception):
    """An interpreter that cannot run the suite (reported by the CLI as one line, exit 2)."""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def engine_info(python: str) -> dict:
    """Versions of the interpreter's engine and numerics, checked to run this checkout's code."""
    try:
        p = subprocess.run([python, "-c", _PROBE], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    except OSError as exc:
        raise EngineError(f"{python}: {exc.strerror or exc}") from None
    except subprocess.TimeoutExpired:
        raise EngineError(f"{python}: no answer in 120 s to importing mujoco") from None
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["exit status %d" % p.returncode])[-1]
        raise EngineError(f"{python}: cannot import mujoco, numpy, scipy and the project: {last}")
    info = json.loads(p.stdout.strip().splitlines()[-1])
    if Path(info["source"]) != ROOT:
        raise EngineError(f"{python}: imports the project from {info['source']}, not this checkout {ROOT}")
    info.pop("source")
    return info


def _label(info: dict, taken: set) -> str:
    label, k = f"mujoco-{info['mujoco']}", 2
    while label in taken:  # the same engine twice: measured twice, kept apart
        label, k = f"mujoco-{info['mujoco']}-{k}", k + 1
    return label


def run_suite(python: str, folder: Path, out_json: Path, seed: int, draws: int, pairs: int,
              progress: Callable[[str], None] = lambda line: None) -> dict:
    """One run of `python -m lab.gap.withheld` into an empty `folder`: its JSON plus the wall
    and CPU time and the load average before and after it."""
    if folder.exists() and any(folder.iterdir()):
        raise EngineError(f"{folder}: not empty (the suite would reuse its logs instead of making them)")
    folder.mkdir(parents=True, exist_ok=True)
    argv = [python, "-m", "lab.gap.withheld", "--seed", str(seed), "--draws", str(draws), "--pairs", str(pairs),
            "--dir", str(folder), "--json", str(out_json)]
    load0, start = os.getloadavg(), datetime.now(timezone.utc)
    r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic()
    tail: deque[str] = deque(maxlen=5)
    proc = subprocess.Popen(argv, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        tail.append(line.rstrip())
        progress(line.rstrip())
    rc = proc.wait()
    wall = time.monotonic() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if rc != 0:
        raise EngineError(f"the suite under {python} exited {rc}: {' | '.join(tail)}")
    data = json.loads(out_json.read_text())
    rows = data["rows"]
    return {"started_utc": start.isoformat(timespec="seconds"), "wall_s": wall,
            "cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
            "diagnosis_s": sum(r["seconds"] for r in rows),
            "loadavg_before": [round(v, 2) for v in load0], "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            "summary": data["summary"], "criteria": criteria(rows),
            "calibration": data["calibration"],
            "cases": [{k: r[k] for k in ("case", "effects", "truth", "top1", "top1_correct", "status", "named",
                                         "named_correct", "gap_before", "shrink", "top1_shrink", "seconds")}
                      for r in rows]}


def criteria(rows: list[dict]) -> dict:
    """Issue 7's criteria on the suite's single-effect rows (offset excluded: unobservable) and
    its vanilla row, one per test of tests/lab/test_gap_withheld.py; `pass` when all hold."""
    from hal.ax12 import RAD_PER_TICK
    from lab.gap.diagnose import MIN_GAP_QUANTA

    min_gap = MIN_GAP_QUANTA * RAD_PER_TICK
    singles = [r for r in rows if len(r["truth"]) == 1 and not r["truth"][0].startswith("offset")]
    visible = [r for r in singles if r["gap_before"] >= min_gap]
    right = [r for r in singles if r["top1_correct"] and not r["truth"][0].startswith("backlash")]
    loose = [r for r in singles if r["top1_correct"] and r["truth"][0].startswith("backlash")]
    vanilla = [r for r in rows if not r["truth"]]
    out = {
        "visible_top1": (sum(r["top1_correct"] for r in visible) / len(visible) >= MIN_VISIBLE_TOP1) if visible else False,
        "none_below_threshold": all(r["status"] == "none" for r in singles if r["gap_before"] < min_gap),
        "shrink_when_right": bool(right) and all(r["top1_shrink"] >= MIN_SHRINK_WHEN_RIGHT for r in right),
        # a backlash draw named right at >= 70 %: apart, as the test keeps it (a chaotic joint)
        "backlash_right": bool(loose) and all(r["top1_shrink"] >= MIN_SHRINK_WHEN_RIGHT for r in loose),
        "vanilla_none": bool(vanilla) and all(r["status"] == "none" and not r["named"] for r in vanilla),
    }
    out["pass"] = all(out.values())
    return out


def _case_log(folder: Path, case: str) -> Path | None:
    found = sorted(folder.glob(f"{case.replace('#', '_')}-*.csv"))
    return found[0] if len(found) == 1 else None


def log_difference(a: Path, b: Path) -> dict:
    """How far two engines' logs of one case are apart: the goals (the same commands: 0) and
    the measured positions, in 10-bit encoder ticks."""
    from hal.ax12 import RAD_PER_TICK
    from lab.logio import read_log

    la, lb = read_log(a), read_log(b)
    if la.meas.shape != lb.meas.shape:
        return {"rows": [len(la.t), len(lb.t)], "comparable": False}
    ticks = np.rint(np.abs(la.meas - lb.meas) / RAD_PER_TICK)
    rows_differing = np.flatnonzero(ticks.max(axis=1) > 0)
    return {"rows": len(la.t), "comparable": True,
            "set_max_abs_rad": float(np.max(np.abs(la.set - lb.set))),
            "meas_max_abs_ticks": int(ticks.max()),
            "meas_samples_differing": float(np.mean(ticks > 0)),
            "first_difference_s": float(la.t[rows_differing[0]]) if rows_differing.size else None}


def _verdict(r: dict) -> str:
    return f"{r['status']}: {', '.join(r['named']) or '-'}"


def compare(engines: list[dict]) -> dict:
    """Case by case against the first engine: the same verdict (status and named effects), the
    same top-1, and the distance between the logs."""
    base = engines[0]
    by_engine = [{r["case"]: r for r in e["cases"]} for e in engines]
    cases = []
    for r0 in base["cases"]:
        name = r0["case"]
        rows = [m.get(name) for m in by_engine]
        entry = {"case": name, "truth": r0["truth"],
                 "verdicts": {e["label"]: (None if r is None else _verdict(r)) for e, r in zip(engines, rows)},
                 "top1": {e["label"]: (None if r is None else r["top1"]) for e, r in zip(engines, rows)},
                 "gap_before_mrad": {e["label"]: (None if r is None else 1000 * r["gap_before"]) for e, r in zip(engines, rows)},
                 "shrink": {e["label"]: (None if r is None else r["shrink"]) for e, r in zip(engines, rows)},
                 "same_verdict": all(r is not None and r["status"] == r0["status"] and sorted(r["named"]) == sorted(r0["named"])
                                     for r in rows),
                 "same_top1": all(r is not None and r["top1"] == r0["top1"] for r in rows),
                 "logs": {}}
        for e in engines[1:]:
            a, b = _case_log(Path(base["dir"]), name), _case_log(Path(e["dir"]), name)
            entry["logs"][e["label"]] = log_difference(a, b) if a and b else None
        cases.append(entry)
    ref = {e["label"]: log_difference(Path(base["dir"]) / "reference.csv", Path(e["dir"]) / "reference.csv")
           for e in engines[1:] if (Path(base["dir"]) / "reference.csv").is_file() and (Path(e["dir"]) / "reference.csv").is_file()}
    keys = sorted(set().union(*(e["summary"] for e in engines)))
    return {"against": base["label"], "cases": cases, "reference_log": ref,
            "same_verdict": sum(c["same_verdict"] for c in cases), "same_top1": sum(c["same_top1"] for c in cases),
            "of": len(cases),
            "summary_keys_differing": [k for k in keys if len({json.dumps(e["summary"].get(k)) for e in engines}) > 1]}


def machine() -> dict:
    cpu = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    u = platform.uname()
    return {"hostname": u.node, "kernel": u.release, "machine": u.machine, "cpu": cpu, "cpus": os.cpu_count()}


def run(pythons: list[str], workdir: Path | None = None, seed: int = SEED, draws: int = DRAWS, pairs: int = PAIRS,
        progress: Callable[[str], None] = lambda line: None) -> dict:
    """The suite under every interpreter's engine, in the order given, and the comparison; the
    logs go to `workdir` (default: a new temporary folder), one folder per engine."""
    infos = [engine_info(p) for p in pythons]  # every interpreter checked before minutes of work
    if workdir is None:
        import tempfile

        workdir = Path(tempfile.mkdtemp(prefix="scarab-bench-engines-"))
    progress(f"{len(pythons)} engine(s), MuJoCo {', '.join(i['mujoco'] for i in infos)}: one suite after the "
             f"other, several minutes each; logs in {workdir}")
    engines, taken = [], set()
    for python, info in zip(pythons, infos):
        label = _label(info, taken)
        taken.add(label)
        progress(f"{label}: the withheld suite (seed {seed}, {draws} draw(s), {pairs} pair(s)) under {python}")
        folder = workdir / label
        result = run_suite(python, folder, workdir / f"withheld-{label}.json", seed, draws, pairs,
                           progress=lambda line, label=label: progress(f"{label}: {line}"))
        engines.append({"label": label, "python": python, "versions": info, "dir": str(folder), **result})
        progress(f"{label}: {result['wall_s']:.0f} s wall, {result['cpu_s']:.0f} s CPU, "
                 f"criteria {'pass' if result['criteria']['pass'] else 'FAIL'}")
    return {"schema": SCHEMA, "suite": {"seed": seed, "draws": draws, "pairs": pairs,
                                        "command": f"python -m lab.gap.withheld --seed {seed} --draws {draws} --pairs {pairs}"},
            "machine": machine(), "engines": engines, "comparison": compare(engines)}


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def markdown_table(result: dict) -> str:
    """The engines and the cases side by side, from a scarab-bench-engines/1 result."""
    engines, cmp = result["engines"], result["comparison"]
    labels = [e["label"] for e in engines]
    s = result["suite"]
    m = result.get("machine", {})
    lines = [f"Withheld suite, seed {s['seed']}, {s['draws']} draw(s), {s['pairs']} pair(s); "
             f"{m.get('cpus', '?')} × {m.get('cpu') or 'CPU'}; engines run one after the other.", "",
             "| engine | started (UTC) | wall | CPU | load avg before → after | reference floor | visible top-1 "
             "| pairs named exactly | vanilla | issue-7 criteria |", "|---|---|---|---|---|---|---|---|---|---|"]
    for e in engines:
        su, c = e["summary"], e["criteria"]
        failed = [k for k, v in c.items() if k != "pass" and not v]
        floor = e.get("calibration", {}).get("reference_gap", {}).get("total")
        lines.append(f"| MuJoCo {e['versions']['mujoco']} | {e['started_utc']} | {e['wall_s']:.0f} s | {e['cpu_s']:.0f} s "
                     f"| {e['loadavg_before'][0]:.1f} → {e['loadavg_after'][0]:.1f} "
                     f"| {'-' if floor is None else f'{1000 * floor:.3f} mrad'} "
                     f"| {_pct(su.get('visible_top1_accuracy'))} of {su.get('visible_single_logs')} "
                     f"| {su.get('pairs_named_exactly')} of {su.get('pairs')} | {su.get('vanilla_status')} "
                     f"| {'pass' if c['pass'] else 'FAIL: ' + ', '.join(failed)} |")
    head = "| case | truth | gap before (mrad) | " + " | ".join(f"verdict {l}" for l in labels)
    head += " | held-out shrink | same verdict |"
    if len(engines) > 1:
        head += " log apart: max ticks, samples |"
    lines += ["", head, "|" + "---|" * (head.count("|") - 1)]
    for c in cmp["cases"]:
        gaps = " / ".join("-" if c["gap_before_mrad"][l] is None else f"{c['gap_before_mrad'][l]:.2f}" for l in labels)
        shrink = " / ".join(_pct(c["shrink"][l]) for l in labels)
        row = (f"| {c['case']} | {', '.join(c['truth']) or '-'} | {gaps} | "
               + " | ".join(c["verdicts"][l] or "-" for l in labels)
               + f" | {shrink} | {'yes' if c['same_verdict'] else '**no**'} |")
        if len(engines) > 1:
            cells = []
            for l in labels[1:]:
                d = c["logs"].get(l)
                cells.append("-" if not d or not d["comparable"] else
                             f"{d['meas_max_abs_ticks']}, {100 * d['meas_samples_differing']:.1f} %")
            row += " " + "; ".join(cells) + " |"
        lines.append(row)
    lines += ["", f"Same verdict in {cmp['same_verdict']} of {cmp['of']} cases, same top-1 in {cmp['same_top1']}; "
                  f"summary keys that differ: {', '.join(cmp['summary_keys_differing']) or 'none'}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m lab.bench.engines", description=__doc__.split("\n\n")[0])
    ap.add_argument("--python", action="append", default=[], help="another engine's interpreter (repeatable)")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--draws", type=int, default=DRAWS)
    ap.add_argument("--pairs", type=int, default=PAIRS)
    ap.add_argument("--dir", help="where the logs go (default: a temporary folder)")
    ap.add_argument("--json", required=True)
    ap.add_argument("--markdown")
    a = ap.parse_args(argv)
    try:
        result = run([sys.executable, *a.python], Path(a.dir) if a.dir else None, a.seed, a.draws, a.pairs,
                     progress=lambda line: print(line, file=sys.stderr, flush=True))
    except EngineError as exc:
        print(f"bench engines: {exc}", file=sys.stderr)
        return 2
    Path(a.json).write_text(json.dumps(result, indent=1))
    table = markdown_table(result)
    if a.markdown:
        Path(a.markdown).write_text(table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
