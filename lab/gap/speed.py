"""Benchmark: `scarab gap` on a 5-minute single-leg log (issue 7: <= 2 minutes here).

    .venv/bin/python -m lab.gap.speed --json out.json [--dir DIR]

Generates (once, cached in DIR) a 5-minute LF log with a femur spring and a vanilla reference
in the world on the block, runs the diagnosis as `scarab gap` does and writes
`scarab-gap-speed/1` JSON: wall and CPU seconds, the machine's load average before and after,
the log length and the verdict. Run it on a quiet machine; numbers from a loaded one say so.
"""
from __future__ import annotations

import argparse
import json
import os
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


def run(root: Path) -> dict:
    from lab.gap.diagnose import diagnose
    from lab.gap.leg_plant import LegPlant

    target, reference = read_log(ensure(TARGET, root)), read_log(ensure(REFERENCE, root))
    load0 = os.getloadavg()
    wall, cpu = time.monotonic(), time.process_time()
    d = diagnose(LegPlant(), target, reference, target_name=TARGET.name, reference_name=REFERENCE.name)
    wall, cpu = time.monotonic() - wall, time.process_time() - cpu
    v = d.result["verdict"]
    return {"schema": "scarab-gap-speed/1", "log_seconds": float(target.t[-1] - target.t[0]), "rows": len(target),
            "wall_s": wall, "cpu_s": cpu, "limit_s": 120.0, "within_limit": wall <= 120.0,
            "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()), "cpus": os.cpu_count(),
            "verdict": [f"{e['effect']}:{e['site']}" for e in v["effects"]], "shrink": v["shrink"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lab.gap.speed")
    ap.add_argument("--dir", default="/tmp/scarab-gap-speed")
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    root = Path(a.dir)
    root.mkdir(parents=True, exist_ok=True)
    out = run(root)
    Path(a.json).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
