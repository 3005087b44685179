#!/usr/bin/env python
"""Start-up, decomposed: the floor's imports, the floor + typer, the floor + typer + every
mbctl module a study imports, and ``mbctl study`` itself, as processes, alternated,
medians (bytecode caching on, as benchmarks/sections/startup.py).

    python benchmarks/startup_ab.py [--reps 9] [--base /path/to/other/checkout]

--base adds the same study run with PYTHONPATH set to another checkout (an A/B of code).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--base", default="")
    args = ap.parse_args()
    py = sys.executable
    study = ["-m", "mbctl.cli", "study", "robots/twolink.urdf", "--ctrl", "erd", "--no-record", "--out"]
    mods = "mbctl.cli, mbctl.study, mbctl.simulate, mbctl.mpc, mbctl.analysis, mbctl.controllers.erd, mbctl.rundir"
    cmds = {
        "floor: import pinocchio, proxsuite, scipy.linalg": [py, "-c", "import pinocchio, proxsuite, scipy.linalg"],
        "floor + typer": [py, "-c", "import pinocchio, proxsuite, scipy.linalg, typer"],
        "floor + typer + the study's mbctl modules": [py, "-c", f"import pinocchio, proxsuite, scipy.linalg, {mods}"],
        "mbctl study --ctrl erd --no-record": [py, *study, "/tmp/mbctl-startup-ab"],
    }
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(ROOT)
    envs = {k: env for k in cmds}
    cwds = {k: ROOT for k in cmds}
    if args.base:
        # run from the other checkout: `python -m` puts the working directory first on
        # sys.path, ahead of PYTHONPATH
        key = f"the same, PYTHONPATH={args.base}"
        cmds[key] = [py, *study, "/tmp/mbctl-startup-ab-base"]
        envs[key] = {**env, "PYTHONPATH": args.base}
        cwds[key] = Path(args.base)
    for k, c in cmds.items():  # warm-up: bytecode, page cache
        subprocess.run(c, capture_output=True, env=envs[k], cwd=cwds[k])
    walls = {k: [] for k in cmds}
    for _ in range(args.reps):
        for k, c in cmds.items():
            t0 = time.perf_counter()
            proc = subprocess.run(c, capture_output=True, env=envs[k], cwd=cwds[k])
            walls[k].append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise SystemExit(f"{' '.join(c)} failed: {proc.stderr.decode()[-500:]}")
    floor = statistics.median(next(iter(walls.values())))
    for k, v in walls.items():
        m = statistics.median(v)
        print(f"{k:55s} {m:.3f} s  {m / floor:.2f}x  (range {min(v):.3f}-{max(v):.3f})")
    print(f"{args.reps} reps, load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
