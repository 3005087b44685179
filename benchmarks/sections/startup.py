"""Section 5, start-up: ``mbctl study ... --no-record`` and ``mbctl --help`` as processes
against the imports they cannot avoid.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from harness import ROOT, figure, log, med, repeat_until_steady


def bench_startup(quick: bool, tmp: Path) -> dict:
    reps = 1 if quick else 9
    py = sys.executable
    script = Path(py).parent / "mbctl"
    mbctl_cmd = [str(script)] if script.exists() else [py, "-m", "mbctl.cli"]
    cmds = {
        "python -c pass": [py, "-c", "pass"],
        "import mbctl": [py, "-c", "import mbctl"],
        "import pinocchio, proxsuite, rerun": [py, "-c", "import pinocchio, proxsuite, rerun"],
        "import pinocchio, proxsuite, scipy.linalg": [py, "-c", "import pinocchio, proxsuite, scipy.linalg"],
        "import typer": [py, "-c", "import typer"],
        "mbctl --help": mbctl_cmd + ["--help"],
        "mbctl study --ctrl erd --no-record": mbctl_cmd
        + ["study", "robots/twolink.urdf", "--ctrl", "erd", "--no-record", "--out", str(tmp / "startup")],
    }
    # Bytecode caching on, as in an installed package (pip compiles it): a
    # PYTHONDONTWRITEBYTECODE in the environment would recompile mbctl on every start.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    for cmd in (cmds["mbctl --help"], cmds["mbctl study --ctrl erd --no-record"]):  # warm-up, writes bytecode
        subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    walls = {k: [] for k in cmds}
    cpus = {k: [] for k in cmds}
    study, floor_cmd = "mbctl study --ctrl erd --no-record", "import pinocchio, proxsuite, scipy.linalg"

    def children_cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    def one_rep():
        for name, cmd in cmds.items():
            c0 = children_cpu()
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=env)
            out, err = proc.communicate()
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(children_cpu() - c0)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err.strip()[-500:]}")
        log(f"  start-up rep {len(walls[study])}")

    # A and B of each figure run back to back in every repetition; the figure is the median
    # of the per-repetition ratios, repeated until they are steady (issue 19 item 3)
    steady = repeat_until_steady(one_rep, lambda: walls[study][-1] / walls[floor_cmd][-1],
                                 min_reps=reps, max_reps=3 * reps, tol=0.08, quick=quick)
    cpu = {k: med(v) for k, v in cpus.items()}
    paired = {k: [a / b for a, b in zip(walls[k], walls[floor_cmd])] for k in cmds}
    m = {k: med(v) for k, v in walls.items()}
    stack = m["import pinocchio, proxsuite, rerun"]
    floor = m["import pinocchio, proxsuite, scipy.linalg"]
    figs = {
        "startup.study_vs_imports": figure(
            med(paired[study]), "x",
            "mbctl study twolink --ctrl erd --no-record (whole process) / "
            "python -c 'import pinocchio, proxsuite, scipy.linalg', wall, run back to back: median of "
            f"{steady['reps']} per-repetition ratios", op="<=", bound=1.5, steady=steady),
        "startup.study_vs_imports_cpu": figure(
            cpu[study] / cpu[floor_cmd], "x", "the same, CPU time (user + system) of the processes: what the load "
            "of other processes does not inflate"),
        "startup.help_vs_typer": figure(
            m["mbctl --help"] / m["import typer"], "x", "mbctl --help / python -c 'import typer'",
            op="<=", bound=2.0),
        "startup.study_vs_import_stack": figure(
            m["mbctl study --ctrl erd --no-record"] / stack, "x",
            "mbctl study twolink --ctrl erd --no-record (whole process) / python -c 'import pinocchio, proxsuite, rerun'"),
        "startup.import_mbctl_vs_import_stack": figure(
            m["import mbctl"] / stack, "x", "python -c 'import mbctl' / importing the heavy stack"),
        "startup.import_mbctl_vs_python": figure(
            m["import mbctl"] / m["python -c pass"], "x", "python -c 'import mbctl' / python -c pass"),
        "startup.cli_help_vs_python": figure(
            m["mbctl --help"] / m["python -c pass"], "x", "mbctl --help / python -c pass"),
    }
    return {"figures": figs, "details": {"reps": steady["reps"], "median_s": m, "all_s": walls, "cpu_median_s": cpu,
                                         "steady": steady, "ratio_of_medians": m[study] / floor,
                                         "mbctl": " ".join(mbctl_cmd)}}
