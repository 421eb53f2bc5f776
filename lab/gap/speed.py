"""Benchmark: `scarab gap` on a 5-minute single-leg log (<= 60 s here, median of repeats).

    .venv/bin/python -m lab.gap.speed --json out.json [--dir DIR] [--repeats 3]

Generates (once, cached in DIR) a 5-minute LF log with a femur spring and a vanilla reference
in the world on the block, runs the diagnosis as `scarab gap` does `--repeats` times and writes
`scarab-gap-speed/2` JSON: per run the wall and CPU seconds and the load average before and
after; their medians; the log length and the verdict of every run. On a shared machine the wall
time carries the other jobs' share of the cores; the CPU time says what the diagnosis itself
costs.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

from lab.datasets import DatasetSpec, collect, write_dataset
from lab.logio import read_log

TARGET = DatasetSpec("gap-speed-5min", targets=165, seed=12, effects=("spring:femur:0.2,-1.0",))
REFERENCE = DatasetSpec("gap-speed-ref", targets=60, seed=11)


def ensure(spec: DatasetSpec, root: Path) -> Path:
    path = root / f"{spec.name}.csv"
    if not path.is_file():
        write_dataset(path, collect(spec))
    return path


LIMIT_S = 60.0


def run_once(target, reference) -> dict:
    from lab.gap.diagnose import diagnose
    from lab.gap.leg_plant import LegPlant

    load0 = os.getloadavg()
    wall, cpu = time.monotonic(), time.process_time()
    d = diagnose(LegPlant(), target, reference, target_name=TARGET.name, reference_name=REFERENCE.name)
    wall, cpu = time.monotonic() - wall, time.process_time() - cpu
    v = d.result["verdict"]
    return {"wall_s": wall, "cpu_s": cpu, "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
            "verdict": [f"{e['effect']}:{e['site']}" for e in v["effects"]], "shrink": v["shrink"]}


def run(root: Path, repeats: int = 3) -> dict:
    target, reference = read_log(ensure(TARGET, root)), read_log(ensure(REFERENCE, root))
    runs = [run_once(target, reference) for _ in range(repeats)]
    wall = statistics.median(r["wall_s"] for r in runs)
    return {"schema": "scarab-gap-speed/2", "log_seconds": float(target.t[-1] - target.t[0]), "rows": len(target),
            "repeats": repeats, "wall_s": wall, "cpu_s": statistics.median(r["cpu_s"] for r in runs),
            "limit_s": LIMIT_S, "within_limit": wall <= LIMIT_S, "cpus": os.cpu_count(), "runs": runs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lab.gap.speed")
    ap.add_argument("--dir", default="/tmp/scarab-gap-speed")
    ap.add_argument("--json", required=True)
    ap.add_argument("--repeats", type=int, default=3, help="diagnoses timed; the medians are reported (default 3)")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {a.repeats}")
    root = Path(a.dir)
    root.mkdir(parents=True, exist_ok=True)
    out = run(root, a.repeats)
    Path(a.json).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
