"""Issue 21's acceptance figures of studies/paper_nmpc.toml on the nonlinear Pinocchio plant
(slow: each full run is 2500 nonlinear MPC steps): nmpc's tip error <= 0.60 / 0.25 mm
(max / RMS), swing at rest <= 0.02 rad, |tau| <= 3.2 N m; and RMS <= 0.40 mm at 0.8x and
1.2x payload (the plant changed, the controller's model not). Timing is not tested here
(benchmarks/sections/nmpc.py measures it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mbctl.study import load_study, simulate

STUDY = Path(__file__).resolve().parent.parent / "studies" / "paper_nmpc.toml"

pytestmark = pytest.mark.slow


def _metrics(overrides=None):
    res, _ = simulate(load_study(STUDY, overrides), ["nmpc"])
    return res["nmpc"].metrics


def test_paper_nmpc_meets_the_targets():
    m = _metrics()
    assert m["status"] == "ok", m
    assert m["e_max_mm"] <= 0.60 and m["e_rms_mm"] <= 0.25, m
    assert m["passive_swing_rad"] <= 0.02, m
    assert m["tau_max_nm"] <= 3.2 + 1e-9, m
    assert m["fallbacks"] == 0, m


@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_paper_nmpc_holds_at_other_payloads(scale):
    m = _metrics({"plant.payload_scale": scale})
    assert m["status"] == "ok", m
    assert m["e_rms_mm"] <= 0.40, m
    assert m["passive_swing_rad"] <= 0.02, m


def test_paper_nmpc_on_the_mujoco_plant_matches_pinocchio():
    """The same study on MuJoCo's plant (the controllers keep Pinocchio's model): erd's
    RMS within 5 % of the Pinocchio plant's, nmpc still within its targets."""
    pytest.importorskip("mujoco")
    out = {}
    for engine in ("pinocchio", "mujoco"):
        res, _ = simulate(load_study(STUDY, {"plant.engine": engine}), ["erd", "nmpc"])
        out[engine] = {name: r.metrics for name, r in res.items()}
    pin_erd, mj_erd = out["pinocchio"]["erd"], out["mujoco"]["erd"]
    assert abs(mj_erd["e_rms_mm"] - pin_erd["e_rms_mm"]) <= 0.05 * pin_erd["e_rms_mm"], (pin_erd, mj_erd)
    nm = out["mujoco"]["nmpc"]
    assert nm["status"] == "ok" and nm["e_max_mm"] <= 0.60 and nm["e_rms_mm"] <= 0.25, nm
    assert nm["passive_swing_rad"] <= 0.02, nm
