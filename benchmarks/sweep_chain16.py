#!/usr/bin/env python
"""A 200-case Monte Carlo on the 16-link chain (issue 19 item 6): two workers, the
progress bar of ``mbctl sweep``, the per-case wall time in sweep.csv, the memory per worker.

    python benchmarks/sweep_chain16.py [--out DIR] [--workers 2] [--seeds 20] [--draws 10]

The study: ``benchmarks/chains.py``'s 16-link chain with the derived defaults' reference and
tuning (``mbctl.defaults.derive_study``), ideal encoders (with 4000 ppr the derived tuning's
quantisation torque is 10 % of the effort limit and the loop diverges: issue 19) and white
angle noise of ``ANGLE_NOISE`` rad, so that the seeds differ. The cases: ``--seeds`` sensor
seeds x ``--draws`` payload draws within +-20 %. The cluster is a Dask LocalCluster started
by ``mbctl sweep --workers`` (one single-threaded worker process each); each row of
sweep.csv carries its case's wall time and its worker's peak memory, and sweep.json the
peak per worker.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

ANGLE_NOISE = 5e-5  # [rad]


def study_toml(out: Path) -> Path:
    from chains import write_chain

    from mbctl.defaults import derive_study

    urdf = write_chain(out / "chains", 16)
    design = derive_study(str(urdf), None)
    lines = ["[study]", f'robot = "{urdf}"', 'name = "chain16_mc"', 'controllers = ["erd"]', ""]
    for section, table in design.items():
        if section == "study":
            continue
        table = dict(table)
        if section == "sensors":
            table.update(encoder_ppr=0, angle_noise=ANGLE_NOISE)
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
        lines.append("")
    if "sensors" not in design:
        lines += ["[sensors]", "encoder_ppr = 0", f"angle_noise = {ANGLE_NOISE}", ""]
    path = out / "chain16_mc.toml"
    path.write_text("\n".join(lines))
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/chain16-mc")
    ap.add_argument("--study", default="", help="a study file to use instead of deriving the design (the "
                    "derived design's search has a time budget, so it may differ between runs)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--draws", type=int, default=10)
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    study = Path(args.study).resolve() if args.study else study_toml(out)
    # mbctl sweep as a user runs it: its own local cluster of --workers processes, its
    # progress bar on this terminal; case_wall_s and each worker's peak memory (VmHWM of
    # the worker process, mbctl.sweep.peak_rss_mb) come back in sweep.csv and sweep.json
    cmd = [sys.executable, "-c", "from mbctl.cli import main; main()", "sweep", str(study),
           "--vary", "sensors.seed=" + ",".join(str(i) for i in range(args.seeds)),
           "--samples", str(args.draws), "--perturb", "plant.payload_scale=±0.2", "--seed", "1",
           "--workers", str(args.workers), "-o", str(out / "sweep")]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd)
    wall = time.perf_counter() - t0
    import csv

    csv_path = out / "sweep" / "sweep.csv"
    if not csv_path.exists():
        print(f"mbctl sweep wrote no {csv_path} (exit {proc.returncode})", file=sys.stderr)
        return 1
    rows = list(csv.DictReader(open(csv_path)))
    meta = json.loads((out / "sweep" / "sweep.json").read_text())
    walls = sorted(float(r["case_wall_s"]) for r in rows if r.get("case_wall_s"))
    statuses = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    report = {
        "command": " ".join(cmd[3:]), "study": str(study),
        "cases": len(rows), "workers": args.workers, "wall_s": wall, "sweep_wall_s": meta.get("wall_s"),
        "exit_code": proc.returncode, "statuses": statuses, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
        "case_wall_s": {"mean": sum(walls) / len(walls) if walls else None,
                        "median": walls[len(walls) // 2] if walls else None, "min": walls[0] if walls else None,
                        "max": walls[-1] if walls else None},
        "worker_peak_rss_mb": meta.get("worker_peak_rss_mb"),
        "csv": str(csv_path),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
