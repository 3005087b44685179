"""A small real sweep on a local Dask cluster with two workers."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.errors import ConfigError
from mbctl.sweep import parse_perturb, parse_vary, plan_sweep, run_sweep

ROOT = Path(__file__).resolve().parents[1]
RAW = {
    "study": {"robot": str(ROOT / "robots" / "twolink.urdf"), "duration": 0.15, "name": "sw"},
    "reference": {"kind": "quintic", "move_time": 0.5, "rest_time": 0.0},
    "mpc": {"Np": 40},
}


def test_sweep_reports_every_case_and_survives_a_failing_one():
    # payload_delta = -0.24 kg leaves the plant almost without payload: it diverges.
    raw = {**RAW, "study": {**RAW["study"], "duration": 0.4}}
    plan = plan_sweep(raw, [parse_vary("plant.payload_delta=-0.24,0.0,0.02")])
    result = run_sweep(raw, "", plan, ["std", "erd"], workers=2)
    assert result.workers == 2
    assert len(result.rows) == 6
    assert {(r["case"], r["controller"]) for r in result.rows} == {
        (c, k) for c in range(3) for k in ("std", "erd")
    }
    failed = [r for r in result.rows if r["status"] != "ok"]
    assert {r["case"] for r in failed} == {0}
    assert all(r["status"] == "diverged" for r in failed)
    assert all("diverged" in r["error"] and r["plant.payload_delta"] == -0.24 for r in failed)
    ok = [r for r in result.rows if r["status"] == "ok"]
    assert len(ok) == 4 and all(r["e_rms_mm"] > 0 for r in ok)


def test_monte_carlo_plan_draws_within_the_band():
    plan = plan_sweep(RAW, [], samples=5, perturb=[parse_perturb("plant.payload_scale=±20%")], seed=3)
    values = [c["plant.payload_scale"] for c in plan.cases]
    assert len(values) == 5 and all(0.8 <= v <= 1.2 for v in values) and len(set(values)) == 5
    again = plan_sweep(RAW, [], samples=5, perturb=[parse_perturb("plant.payload_scale=±20%")], seed=3)
    assert [c["plant.payload_scale"] for c in again.cases] == values


def test_bad_sweep_keys_fail_before_any_work():
    with pytest.raises(ConfigError, match="plant.payload"):
        plan_sweep(RAW, [parse_vary("plant.payload=1,2")])
    with pytest.raises(ConfigError, match="expected section.key"):
        parse_vary("Np=1,2")
    with pytest.raises(ConfigError, match="--samples"):
        plan_sweep(RAW, [], perturb=[parse_perturb("plant.payload_scale=±20%")])


def test_sweep_cli_writes_csv_and_figure(tmp_path):
    study = tmp_path / "s.toml"
    study.write_text(
        f'[study]\nrobot = "{ROOT / "robots" / "twolink.urdf"}"\nduration = 0.15\ncontrollers = ["erd"]\n'
        '[reference]\nmove_time = 0.5\nrest_time = 0.0\n[mpc]\nNp = 40\n'
    )
    res = CliRunner().invoke(
        app, ["sweep", str(study), "--vary", "mpc.Np=30,40", "--workers", "2", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(open(tmp_path / "o" / "sweep.csv")))
    assert [r["mpc.Np"] for r in rows] == ["30", "40"] and all(r["status"] == "ok" for r in rows)
    assert (tmp_path / "o" / "sweep.png").stat().st_size > 10_000


def test_sweep_over_a_text_key_plots_categories(tmp_path):
    from mbctl.sweep import plot_sweep

    plan = plan_sweep(RAW, [parse_vary("mpc.output=kinematic,linear")])
    result = run_sweep(RAW, "", plan, ["erd"], workers=1)
    assert [r["mpc.output"] for r in result.rows] == ["kinematic", "linear"]
    assert plot_sweep(result, tmp_path / "s.png").stat().st_size > 10_000


def test_sweep_on_an_existing_scheduler_by_address():
    """--scheduler tcp://...: the same tasks on a cluster that mbctl did not start."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        plan = plan_sweep(RAW, [parse_vary("mpc.Np=30,40")])
        result = run_sweep(RAW, "", plan, ["erd"], scheduler=cluster.scheduler_address)
    assert result.workers == 1 and [r["status"] for r in result.rows] == ["ok", "ok"]


def test_unreachable_scheduler_is_a_clear_error():
    plan = plan_sweep(RAW, [parse_vary("mpc.Np=30")])
    with pytest.raises(ConfigError, match="cannot reach a Dask scheduler"):
        run_sweep(RAW, "", plan, ["erd"], scheduler="tcp://127.0.0.1:9")
