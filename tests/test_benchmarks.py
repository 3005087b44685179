"""The benchmark suite still runs: ``python benchmarks/run.py --quick --json`` gives every
figure with a finite value. No timing is asserted (quick sizes mean nothing)."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # see pyproject: run by `pytest --all` (and CI), not by plain `pytest`

FIGURES = [
    # 1. control step
    "step.erd_vs_limit",
    "step.erd_noFastPath_vs_fastPath",
    "step.erd_noFastPath_vs_limit",
    # 2. output-band QP
    "bench2.cvxpy_vs_mbctl",
    "bench2.mbctl_vs_proxsuite",
    "bench2.mbctl_vs_best_bare_proxsuite",
    "bench2.mbctl_vs_proxsuite_started_like_mbctl",
    "bench2.warm_vs_cold_iterations",
    "bench2.mbctl_vs_warm_iterations",
    "bench2.warm_vs_cold_time",
    "bench2.du_max_diff_proxsuite",
    "bench2.du_max_diff_cvxpy",
    "bench2.du_max_diff_exact",
    "bench2.cvxpy_defaults_vs_exact",
    # 3. study throughput
    "study.realtime_record_off",
    "study.realtime_record_on",
    "study.recording_overhead",
    "study.closed_loop_realtime",
    "study.throughput_norecord",
    "study.throughput_record",
    "loop.step_vs_aba_floor",
    # 3b. integrators
    "integrator.paper_tip_err_mm_rk4",
    "integrator.paper_tip_err_mm_rosenbrock",
    "integrator.paper_printed_change_mm_auto",
    # 4. scaling
    "scaling.step_vs_Np_exponent",
    "scaling.step_fast_path_vs_Np_exponent",
    "scaling.build_vs_Np_exponent",
    "scaling.step_exponent",
    "scaling.ctrl_vs_links_exponent",
    "scaling.plant_vs_links_exponent",
    "scaling.study_realtime_n32",
    "scaling.peak_rss_mb_n32",
    "scaling.linearize_ms_n32",
    "scaling.derive_s_n32",
    # 5. start-up
    "startup.study_vs_imports",
    "startup.study_vs_imports_cpu",
    "startup.help_vs_typer",
    "startup.study_vs_import_stack",
    "startup.import_mbctl_vs_import_stack",
    "startup.import_mbctl_vs_python",
    "startup.cli_help_vs_python",
    # 7. tune (the walls of whole tunes are not run in --quick)
    "tune.prescreen_parallel_vs_serial",
]
SWEEP_FIGURES = ["sweep.wall_2_vs_1_workers", "sweep.wall_1_worker_vs_in_process", "sweep.2w_vs_1w"]
# with the optional solvers (mbctl[solvers], in the test extra)
SOLVER_FIGURES = ["bench2.mbctl_vs_fastest", "bench2.mbctl_default_vs_fastest", "bench2.mbctl_proxsuite_vs_fastest",
                  "box.mbctl_vs_daqp", "box.mbctl_default_vs_daqp", "box.mbctl_proxsuite_vs_daqp"]


@pytest.fixture(scope="module")
def report() -> dict:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_quick_run_reports_every_figure_finite(report):
    assert report["quick"] is True
    figures = report["figures"]
    expected = list(FIGURES)
    if importlib.util.find_spec("mbctl.sweep") is not None:
        expected += SWEEP_FIGURES
    else:
        assert report["details"]["scaling"]["sweep"]["available"] is False
    if all(importlib.util.find_spec(m) is not None for m in ("piqp", "daqp")):
        expected += SOLVER_FIGURES
    else:
        assert report["details"]["solvers"]["available"] is False
    missing = [k for k in expected if k not in figures]
    assert not missing, f"figures missing from the JSON: {missing}"
    for key, fig in figures.items():
        if fig.get("status") == "not measurable":  # (sweep.2w_vs_1w without two free cores)
            assert fig["value"] is None and fig["met"] is None and fig["reason"], fig
            continue
        assert _finite(fig["value"]), f"{key} = {fig['value']!r} is not finite"
        assert fig["p99"] is None or _finite(fig["p99"]), f"{key} p99 = {fig['p99']!r}"
        assert isinstance(fig["unit"], str) and isinstance(fig["what"], str) and fig["what"]
        assert fig["met"] in (None, True, False)
        assert (fig["target"] is None) == (fig["met"] is None)


def test_quick_run_reports_the_machine_and_the_profile(report):
    machine = report["machine"]
    assert machine["cpu_count"] == __import__("os").cpu_count()
    assert _finite(report["wall_s"])
    details = report["details"]
    assert set(details) >= {"step", "bench2", "study", "scaling", "startup"}
    rows = details["study"]["profile"]["rows"]
    entries = {r["entry"].strip() for r in rows}
    for name in ("plant step (Plant.step)", "controller step (MPCController.step)",
                 "sensors (Sensors.measure)", "recording (write_recording)"):
        assert name in entries
    assert all(_finite(r["s"]) for r in rows)
    for key in ("ctrl_step", "limit", "ctrl_step_no_fast_path"):
        d = details["step"][key]
        assert _finite(d["median_us"]) and _finite(d["p99_us"]) and d["n"] > 0
    assert [r["Np"] for r in details["scaling"]["Np"]] and [r["links"] for r in details["scaling"]["links"]]


def test_a_figure_that_cannot_be_measured_says_so_in_the_json_and_the_table():
    """sweep.2w_vs_1w without two free cores: value null (not a bare NaN, which strict JSON
    parsers refuse), neither met nor failed, the reason given, "not measurable" printed."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from harness import figure
    from render import render
    from sections.sweep import not_measurable

    fig = not_measurable(figure(math.nan, "x", "2 workers / 1", op="<=", bound=0.6), "1.0 free cores")
    text = json.dumps({"sweep.2w_vs_1w": fig}, allow_nan=False)
    assert json.loads(text)["sweep.2w_vs_1w"]["status"] == "not measurable"
    assert fig["value"] is None and fig["met"] is None and fig["target"] == "<= 0.6"
    machine = {k: "?" for k in ("loadavg_start", "loadavg_end", "python", "numpy", "pinocchio", "proxsuite",
                                "cvxpy", "osqp")}
    report = {"quick": False, "machine": {**machine, "cpu_count": 2}, "wall_s": 1.0,
              "figures": {"sweep.2w_vs_1w": fig}, "details": {"scaling": {}}}
    row = next(line for line in render(report).splitlines() if "2w_vs_1w" in line)
    assert "not measurable" in row and "1.0 free cores" in row and "nan" not in row.lower()
