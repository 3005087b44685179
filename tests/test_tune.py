"""`mbctl tune` end to end on one arm, with a small budget: the real linear analysis, the
real sweep machinery on a local Dask cluster, and the nonlinear plant (nothing mocked)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbctl._util import tomllib
from mbctl.cli import app
from mbctl.tune import MAX_WEIGHT, MIN_DECAY, RELIN_TWINS

ROBOTS = Path(__file__).resolve().parent.parent / "robots"
# A short study (the move and 0.9 s of rest) and a grid narrowed by --set (the fixed keys
# leave their axes): Nc = 1 and the Kalman estimate, so the first pass stays small.
SETS = ["study.duration=4.5", "mpc.Nc=1", 'estimator.kind="kalman"', "estimator.accel_noise=5"]


def _invoke(args):
    return CliRunner().invoke(app, args, catch_exceptions=False)

def _run_tuned(out, tmp_path):
    """Run the written tuned.toml as it is (std and erd); (summary, erd, std), both ok."""
    run = tmp_path / "run"
    res = _invoke(["study", str(out / "tuned.toml"), "--ctrl", "std", "--ctrl", "erd", "--no-record",
                   "--out", str(run), "--quiet"])
    assert res.exit_code == 0, res.output
    summary = json.loads((run / "summary.json").read_text())
    erd, std = summary["controllers"]["erd"], summary["controllers"]["std"]
    assert erd["status"] == "ok" and std["status"] == "ok"
    return summary, erd, std



def _tune(arm: str, out, budget: int, workers: int, sets) -> tuple:
    """`mbctl tune robots/<arm>.urdf` with one seed: (its output, the candidates.csv rows)."""
    args = ["tune", str(ROBOTS / f"{arm}.urdf"), "--budget", str(budget), "--seeds", "1", "--workers",
            str(workers), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    res = _invoke(args)
    assert res.exit_code == 0, res.output
    return res.output, list(csv.DictReader(open(out / "candidates.csv")))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "fourlink-tune"
    output, rows = _tune("fourlink", out, budget=3, workers=2, sets=SETS)
    return out, rows, output


@pytest.mark.slow  # the plant pass is a sweep on a local Dask cluster (--workers 2)
def test_tune_writes_a_study_that_runs_and_reproduces_its_plant_figures(tuned, tmp_path):
    out, rows, _ = tuned
    chosen = [r for r in rows if r["chosen"] == "1"]
    assert len(chosen) == 1
    c = chosen[0]
    study = tomllib.loads((out / "tuned.toml").read_text())
    # the tuned study carries the chosen candidate's keys
    assert study["mpc"]["Np"] == int(c["Np"]) and study["mpc"]["Nc"] == int(c["Nc"])
    assert math.isclose(float(study["mpc"]["R"]), float(c["R"]), rel_tol=1e-9)
    assert study["estimator"]["kind"] == c["estimator"] == "kalman"
    assert Path(study["study"]["robot"]).is_absolute() and Path(study["study"]["sidecar"]).is_absolute()
    summary, erd, std = _run_tuned(out, tmp_path)
    # seed 0 is the study's own sensors: the tuned study reproduces the plant pass exactly
    assert math.isclose(erd["e_rms_mm"], float(c["e_rms_mm"]), rel_tol=1e-6)
    assert math.isclose(erd["e_max_mm"], float(c["e_max_mm"]), rel_tol=1e-6)
    assert math.isclose(erd["passive_swing_rad"], float(c["passive_swing_rad"]), rel_tol=1e-6)
    assert math.isclose(std["e_rms_mm"], float(c["std_e_rms_mm"]), rel_tol=1e-6)
    assert summary["analysis"]["stable"] is True


@pytest.mark.slow  # the plant pass is a sweep on a local Dask cluster (--workers 2)
def test_the_chosen_candidate_meets_the_constraints_and_is_the_best_feasible(tuned):
    out, rows, output = tuned
    c = next(r for r in rows if r["chosen"] == "1")
    assert c["screen"] == "pass" and c["verdict"] == "ok"
    assert float(c["growth_rate_per_s"]) <= -MIN_DECAY
    assert float(c["passive_swing_rad"]) <= 0.05
    assert float(c["tau_max_nm"]) <= 0.99 * 3.2  # fourlink.urdf's effort limit [N m]
    assert float(c["std_ratio"]) <= 0.1
    run = [r for r in rows if r["plant_run"] == "1"]
    first = [r for r in run if r["source"] not in ("relin", "angle")]
    assert 2 <= len(first) <= 4  # the budget of 3, and the study's own tuning if it survived
    # the fallback tiers (relinearised twins, then the quantisation-angle-only failures)
    # run only when the first plant pass found nothing, at most RELIN_TWINS + the budget
    if len(run) > len(first):
        assert all(r["verdict"] != "ok" for r in first) and len(run) <= len(first) + RELIN_TWINS + 3
    for r in run:  # the objective as documented, from the CSV's own columns
        assert math.isclose(float(r["objective"]), float(r["e_rms_mm"]) + MAX_WEIGHT * float(r["e_max_mm"]),
                            rel_tol=1e-5)
    feasible = [r for r in run if r["verdict"] == "ok"]
    assert float(c["objective"]) == min(float(r["objective"]) for r in feasible)
    # a candidate that failed the first pass never reached the plant
    assert all(r["screen"] == "pass" for r in run)
    assert any(r["screen"] != "pass" for r in rows)
    assert f"*{c['id']}" in output


@pytest.mark.slow  # the plant pass is a sweep on a local Dask cluster (--workers 2)
def test_pareto_figure_and_csv_are_consistent(tuned):
    out, rows, _ = tuned
    png = (out / "pareto.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert len({r["id"] for r in rows}) == len(rows)
    for r in rows:  # linear figures for every candidate analysed, plant figures exactly for those run
        # not analysed: out of time, failed, or left once the pass had found enough survivors
        assert r["stable"] in ("0", "1") or r["screen"] in ("budget", "failed", "enough")
        assert (r["e_rms_mm"] != "") == (r["plant_run"] == "1")


def test_no_candidate_exits_1_naming_the_constraint(tmp_path):
    """Np = 5 ends long before fourlink's horizon sum takes its final sign: every gain has
    the wrong sign, whatever the remaining axes (the estimate and Nc)."""
    res = CliRunner().invoke(app, ["tune", str(ROBOTS / "fourlink.urdf"), "--set", "mpc.Np=5", "--set",
                                   "mpc.R=1", "--set", "mpc.passive_weight=0", "--out", str(tmp_path / "t")])
    assert res.exit_code == 1
    assert "no candidate passed the linear first pass" in res.output
    assert "unstable" in res.output
    assert (tmp_path / "t" / "candidates.csv").is_file() and not (tmp_path / "t" / "tuned.toml").exists()
    # it still writes the nearest candidate, saying what it fails, and why each rule failed
    best = (tmp_path / "t" / "best.toml").read_text()
    assert "# NOT a design that meets every rule" in best and "unstable" in best
    assert "why each rule failed" in res.output
    line = next(x for x in res.output.splitlines() if "a stable linear closed loop" in x)
    n = sum(1 for r in csv.DictReader(open(tmp_path / "t" / "candidates.csv")) if r["screen"] != "budget")
    assert f"failed {n:4d} of {n:4d}" in line  # every judged candidate fails stability
    rows = list(csv.DictReader(open(tmp_path / "t" / "candidates.csv")))
    assert all("unstable" in r["unmet"] for r in rows if r["screen"] == "unstable")


# Issue 9 item 4 on a new arm: the two-input arm, whose erd the fixed model at q0 limits
# (its elbow moves far from q0), with a small budget. The grid is narrowed by --set to one
# horizon, Nc, R and the low-noise Kalman estimate, leaving the passive weight's axis;
# the relinearised twins of the plant pass are what meets the RMS ratio.
ITEM4_ARM = "threelink_2in"
ITEM4_SETS = ["mpc.Np=144", "mpc.Nc=4", "mpc.R=[0.467, 1.067]", 'estimator.kind="kalman"',
              "estimator.accel_noise=1"]


@pytest.mark.slow
def test_tune_on_a_new_arm_writes_a_study_meeting_issue_9_item_4(tmp_path):
    from mbctl.robot import Robot
    from mbctl.tune import SWING_BOUND, STD_RATIO, TAU_MARGIN

    out = tmp_path / "tune"
    output, rows = _tune(ITEM4_ARM, out, budget=2, workers=1, sets=ITEM4_SETS)
    chosen = next(r for r in rows if r["chosen"] == "1")
    # the fixed model did not meet every constraint; a relinearised twin did
    assert chosen["source"] == "relin" and int(chosen["relinearize_every"]) > 0
    assert not any(r["verdict"] == "ok" for r in rows if r["source"] != "relin" and r["plant_run"] == "1")
    # the written study, run as it is: item 4's constraints on its own figures
    summary, erd, std = _run_tuned(out, tmp_path)
    assert erd["e_rms_mm"] <= STD_RATIO * std["e_rms_mm"]
    assert erd["passive_swing_rad"] <= SWING_BOUND
    effort = Robot.load(str(ROBOTS / f"{ITEM4_ARM}.urdf"), None).effort_limit
    assert erd["tau_max_nm"] <= TAU_MARGIN * float(min(effort))
    assert summary["analysis"]["stable"] is True
    assert summary["analysis"]["growth_rate_per_s"] <= -MIN_DECAY
