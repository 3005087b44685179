#!/usr/bin/env python
"""mbctl benchmark suite (issues 5, 12): one command, every figure a ratio measured side by side.

    python benchmarks/run.py            full run (about a minute), a readable table on stdout
    python benchmarks/run.py --json     the same figures, machine-readable, on stdout
    python benchmarks/run.py --quick    tiny sizes (about 15 s): proves the suite still runs;
                                        its numbers mean nothing and nothing asserts on them
    python benchmarks/run.py --profile  adds a statement-by-statement cost breakdown of the
                                        controller step, the plant step and the sensors
    python benchmarks/run.py --burner   runs a CPU burner on one core beside the suite (the
                                        rule's "full run at load about 2" on a quiet 2-core
                                        machine); the report's "rule" block says, for the QP and
                                        start-up figures, the load each was measured at

Absolute times on a shared machine with two cores are noise, so every figure is a ratio
of two things timed in the same run, in alternation (A, B, A, B, ...), on the same inputs.
Each call is timed alone with ``time.perf_counter_ns``, the garbage collector off; figures
give the median and the 99th percentile over all repetitions. Absolute times are printed
in [brackets] to give a sense of scale, not to compare across machines. Progress goes to
stderr.

Sections:

1. Control step, paper tuning (twolink, erd, Np = 110, Nc = 1, input box only): the
   whole ``ctrl.step(k, q_meas, v_est)`` against the algorithmic limit, the closed-form
   clip of the scalar QP in numpy on the same x and z; and fast_path=False (ProxSuite at
   every step). Measurements recorded from one closed-loop run are replayed.
2. Output-band QP (bench2, Nc = 10, 2 Np band rows): mbctl's step against the same QP
   through cvxpy + OSQP and against a bare ProxSuite call on the same matrices; warm
   start against no initial guess; agreement of du. The bench2 loop itself may diverge
   with its default band, so the states come from the stable erd run above.
3a. The closed-loop step (sensors, ctrl.step, plant RK4; recording off) against the pin.aba
   calls it cannot avoid, alternated (benchmarks/sections/loop.py).
3. Study throughput (twolink, quintic 2.5 s, erd, nonlinear plant): simulated seconds per
   wall second with recording off and on, and where the time goes (pyinstrument).
3b. Plant integrators (benchmarks/sections/integrator.py): RK4 and Rosenbrock against a
   converged reference on the paper's study and on a 32-link chain, and their cost.
4. Scaling: step cost against Np, and against the chain length (generated planar chains
   of 2..32 links: the closed-loop step's exponent), the 32-link chain's study speed,
   memory, linearisation and derived defaults; sweep wall time against workers.
5. Start-up: ``mbctl study ... --no-record`` as a process against ``import mbctl`` and
   against importing the heavy stack.
6. Peers (benchmarks/sections/peers.py): the paper's step posed to qpmpc (solved with
   DAQP) and to do-mpc, on mbctl's own x(k), r_J(k), u(k-1); time a step against
   ``ctrl.step``, alternated, and the first input against mbctl's. Needs the optional
   extra ``mbctl[peers]``; skipped with a note without it, and in ``--quick``.
7. Tune (benchmarks/sections/tune.py): the linear pre-screen on forked processes against
   the serial one, and the wall of a default-budget ``mbctl tune`` on the two-link arm and
   the 16-link chain (whole processes, stopped at a cap).
8. Nonlinear MPC (benchmarks/sections/nmpc.py): one nmpc step of studies/paper_nmpc.toml,
   wall and CPU time, against the linear erd step of the same study, alternated; the
   comparison with a bare Crocoddyl solve is skipped with a note when Crocoddyl does not
   work beside the installed Pinocchio.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # harness, sections, render beside this file

from harness import T_START, Setup, _load, git_state, log, versions  # noqa: E402
from render import render  # noqa: E402
from sections.bench2 import bench_band  # noqa: E402
from sections.integrator import bench_integrator  # noqa: E402
from sections.loop import bench_loop  # noqa: E402
from sections.nmpc import bench_nmpc  # noqa: E402
from sections.peers import bench_peers  # noqa: E402
from sections.micro import micro_breakdown  # noqa: E402
from sections.scaling import bench_scaling  # noqa: E402
from sections.solvers import bench_solvers  # noqa: E402
from sections.startup import bench_startup  # noqa: E402
from sections.step import bench_step  # noqa: E402
from sections.study import bench_study  # noqa: E402
from sections.tune import bench_tune  # noqa: E402


# The figures the rule "meet their targets in a full run at load about 2" is about.
RULE_FIGURES = ("bench2.mbctl_vs_fastest", "bench2.mbctl_default_vs_fastest", "box.mbctl_vs_daqp",
                "box.mbctl_default_vs_daqp", "startup.study_vs_imports")
RULE_LOAD = 2.5  # the highest 1-minute load average that still counts as "about 2" on 2 cores


def start_burner():
    """A process that spins one core until killed (``--burner``)."""
    import subprocess

    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def rule_block(figures: dict, burner: bool) -> dict:
    """For each figure of RULE_FIGURES in this run: its value, whether it met its target,
    the load average while it was measured, and whether that load is the rule's (<= RULE_LOAD)."""
    rows = {}
    for key in RULE_FIGURES:
        f = figures.get(key)
        if f is None:
            continue
        load = f.get("load1")
        rows[key] = {"value": f["value"], "target": f["target"], "met": f["met"], "load1": load,
                     "at_rule_load": None if load is None else bool(load[1] <= RULE_LOAD)}
    return {"condition": f"a full run at a 1-minute load average of about 2 (<= {RULE_LOAD}) on 2 cores",
            "burner": burner, "figures": rows,
            "holds": bool(rows) and all(r["met"] and r["at_rule_load"] for r in rows.values())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes; proves the suite runs (CI)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")
    ap.add_argument("--profile", action="store_true", help="add a statement-level cost breakdown")
    ap.add_argument("--burner", action="store_true", help="a CPU burner on one core beside the run (load about 2)")
    ap.add_argument("--only", default="", help="comma-separated sections: step,bench2,solvers,loop,study,integrator,scaling,startup,peers,tune,nmpc")
    args = ap.parse_args(argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()}

    report = {"schema": 1, "quick": args.quick, "machine": versions(), "figures": {}, "details": {}}
    report["machine"]["loadavg_start"] = _load()
    report["machine"]["git"] = git_state()
    burner = start_burner() if args.burner else None
    report["machine"]["burner"] = burner is not None
    with tempfile.TemporaryDirectory(prefix="mbctl-bench-") as tmpdir:
        tmp = Path(tmpdir)
        log(f"set-up: twolink, erd closed loop ({'quick' if args.quick else 'full'})")
        S = Setup(args.quick)
        plan = [
            ("step", "1/5 control step", lambda: bench_step(S, args.quick)),
            ("bench2", "2/5 output-band QP (bench2)", lambda: bench_band(S, args.quick)),
            ("solvers", "2b/5 QP solvers (proxsuite, piqp, daqp)", lambda: bench_solvers(S, args.quick)),
            ("loop", "3a/5 closed-loop step vs the pin.aba floor", lambda: bench_loop(S, args.quick)),
            ("study", "3/5 study throughput", lambda: bench_study(S, args.quick, tmp)),
            ("integrator", "3b/5 plant integrators (rk4, rosenbrock) against a converged reference",
             lambda: bench_integrator(args.quick, tmp)),
            ("scaling", "4/5 scaling (Np, links, sweep)", lambda: bench_scaling(S, args.quick, tmp)),
            ("startup", "5/5 start-up", lambda: bench_startup(args.quick, tmp)),
            ("peers", "6/6 peers: qpmpc + DAQP, do-mpc (the [peers] extra)", lambda: bench_peers(S, args.quick)),
            ("tune", "7 tune: the pre-screen and the wall of mbctl tune", lambda: bench_tune(args.quick, tmp)),
            ("nmpc", "8 nonlinear MPC step (paper_nmpc) vs erd, and Crocoddyl", lambda: bench_nmpc(S, args.quick)),
        ]
        for key, title, fn in plan:
            if only and key not in only:
                continue
            log(title)
            part = fn()
            report["figures"].update(part["figures"])
            report["details"][key] = part["details"]
        if args.profile:
            log("statement-level breakdown (--profile)")
            report["details"]["micro"] = micro_breakdown(S)
    if burner is not None:
        burner.kill()
        burner.wait()
    report["machine"]["loadavg_end"] = _load()
    report["rule"] = rule_block(report["figures"], burner is not None)
    report["wall_s"] = time.perf_counter() - T_START
    log(f"done in {report['wall_s']:.1f} s")
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
