"""The benchmarks' peers section (issue 12, item 4; benchmarks/sections/peers.py).

Without the optional extra ``mbctl[peers]`` (and in ``--quick``) the section reports a
skip note and no figure; with it, qpmpc + DAQP and do-mpc, posed the paper's step on
mbctl's own x(k), r_J(k) and u(k-1), must give mbctl's first input.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
PEERS = ("qpmpc", "qpsolvers", "daqp", "do_mpc", "casadi")


@pytest.fixture(scope="module")
def setup():
    sys.path.insert(0, str(BENCH))
    try:
        from harness import Setup

        yield Setup(quick=True)  # 300 steps of the paper's erd closed loop
    finally:
        sys.path.remove(str(BENCH))


def test_quick_mode_skips_the_peers_with_a_note(setup):
    from sections.peers import bench_peers

    out = bench_peers(setup, quick=True)
    assert out["figures"] == {}
    assert out["details"]["available"] is False
    assert "--quick" in out["details"]["note"]


def test_a_missing_peer_package_skips_the_section_with_the_extra_named():
    """A fresh process in which ``import do_mpc`` fails (``sys.modules[name] = None`` is
    Python's way to make an import fail); the section runs for real (quick=False)."""
    code = (
        "import sys, json; sys.modules['do_mpc'] = None; sys.path.insert(0, sys.argv[1]);"
        "from harness import Setup; from sections.peers import bench_peers;"
        "print(json.dumps(bench_peers(Setup(True), quick=False)))"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(BENCH)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["figures"] == {}
    d = out["details"]
    assert d["available"] is False and "do_mpc" in d["missing"]
    assert "mbctl[peers]" in d["note"]
    # the note on the progress log names what is missing (with the extra absent, all of it)
    note = next(line for line in proc.stderr.splitlines() if "peers:" in line)
    assert "do_mpc" in note and "missing" in note and "section skipped" in note


@pytest.mark.slow  # do-mpc builds its NLP twice (about 5 s)
@pytest.mark.skipif(any(importlib.util.find_spec(m) is None for m in PEERS),
                    reason="needs the optional extra mbctl[peers]")
def test_peers_first_input_agrees_with_mbctl(setup):
    from sections.peers import TOL_NM, bench_peers

    out = bench_peers(setup, quick=False, n_qpmpc=60, n_dompc=3, reps=1)
    f, d = out["figures"], out["details"]
    assert d["available"] is True and d["fast_path_fraction"] == 1.0  # the paper's step
    for key in ("qpmpc_daqp", "qpmpc_qpsolvers", "dompc"):
        fig = f[f"peers.{key}_first_input_diff"]
        assert fig["value"] <= TOL_NM and fig["met"] is True, (key, fig["value"])
    for key in ("qpmpc_daqp_vs_mbctl", "qpmpc_qpsolvers_daqp_vs_mbctl", "dompc_vs_mbctl"):
        v = f[f"peers.{key}"]["value"]
        assert math.isfinite(v) and v > 0, (key, v)
    if d["mbctl_compiled_step_timed"]:  # mbctl's compiled step (numba) timed beside them
        assert d["mbctl_compiled_vs_step_max_abs_diff_Nm"] <= TOL_NM
        assert math.isfinite(f["peers.qpmpc_daqp_vs_mbctl_compiled"]["value"])
    # a box that binds: the peers against the closed-form clip of the scalar QP
    sat = d["saturating_check"]
    assert sat["daqp"]["qp_steps"] > 0
    assert sat["daqp"]["qpmpc_daqp_vs_exact_Nm"] <= TOL_NM
    assert sat["daqp"]["mbctl_vs_exact_Nm"] <= TOL_NM
    assert sat["daqp"]["dompc_vs_exact_Nm"] <= 1e-6  # IPOPT: interior point at a bound
