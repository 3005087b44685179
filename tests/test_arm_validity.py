"""Issue 20, item 3: any valid arm runs, or is refused by a rule that names the joint.
The arms are variants of robots/twolink.urdf written by the tests: one joint, a passive
joint without a spring (a free rigid mode), fully actuated with narrow limits, a <mimic>
joint; and start poses, derived or given, always inside the joint limits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.errors import RobotError
from mbctl.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
URDF = (ROOT / "robots" / "twolink.urdf").read_text()
SIDECAR = (ROOT / "robots" / "twolink.toml").read_text().split("[defaults]")[0]
runner = CliRunner()
PASSIVE_LIMIT = '<limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>'


def _one_line_error(res, *needles):
    assert res.exit_code == 1, res.output
    err = [ln for ln in res.stderr.splitlines() if not ln.startswith("mbctl: warning: ")]
    assert len(err) == 1 and err[0].startswith("mbctl: error: ") and "Traceback" not in res.output, res.stderr
    for needle in needles:
        assert needle in err[0], err[0]


def one_joint(tmp: Path) -> Path:
    urdf = URDF[:URDF.index('  <joint name="joint_B"')] + URDF[URDF.index('  <joint name="tip_joint"'):]
    urdf = urdf.replace('<parent link="link2"/>\n    <child link="tip"/>\n    <origin xyz="0 0.155 0"',
                        '<parent link="link1"/>\n    <child link="tip"/>\n    <origin xyz="0 0.170 0"')
    side = SIDECAR[:SIDECAR.index("[joints.joint_B]")] + SIDECAR[SIDECAR.index("[output]"):]
    side = side.replace("q0 = [0.0, 0.0]", "q0 = [0.0]")
    return _write(tmp, "one", urdf, side)


def zero_stiffness(tmp: Path) -> Path:
    return _write(tmp, "zero", URDF, SIDECAR.replace("stiffness = 0.1772", "stiffness = 0.0"))


def fully_actuated(tmp: Path, lower=0.5, upper=2.0) -> Path:
    urdf = URDF.replace(PASSIVE_LIMIT, f'<limit lower="{lower}" upper="{upper}" effort="1.0" velocity="50"/>')
    side = SIDECAR.replace("actuated = false       # passive joint with a torsional spring", "actuated = true")
    side = side.replace('frames = ["tip"]\naxes = ["x"]', 'frames = ["tip", "tip"]\naxes = ["x", "y"]')
    side = side[:side.index("[linearization]")]
    return _write(tmp, "full", urdf, side)


def _write(tmp: Path, name: str, urdf: str, side: str) -> Path:
    (tmp / f"{name}.toml").write_text(side)
    (tmp / f"{name}.urdf").write_text(urdf)
    return tmp / f"{name}.urdf"


def _study(urdf: Path, out: Path, *extra: str):
    return runner.invoke(app, ["study", str(urdf), "--no-record", "-q", "--json", "--out", str(out),
                               "--ctrl", "std", "--ctrl", "erd", "--set", "study.duration=0.3", *extra])


def test_a_one_joint_arm_runs_in_every_command(tmp_path):
    urdf = one_joint(tmp_path)
    for cmd in ("info", "analyze"):
        res = runner.invoke(app, [cmd, str(urdf), "--json"])
        assert res.exit_code == 0, res.output
    info = json.loads(runner.invoke(app, ["info", str(urdf), "--json"]).stdout)
    assert len(info["joints"]) == 1 and info["non_minimum_phase"] is False
    res = _study(urdf, tmp_path / "run")
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    assert m["std"]["status"] == m["erd"]["status"] == "ok" and m["erd"]["e_rms_mm"] < 5


def test_a_passive_joint_without_a_spring_is_a_free_rigid_mode_that_runs(tmp_path):
    """In the horizontal plane, no spring and no gravity: every angle of joint_B is an
    equilibrium (an acrobot's passive shoulder). The analysis says marginal, the run runs."""
    urdf = zero_stiffness(tmp_path)
    # the design is given (the derived search over horizons is another matter, and slow here)
    design = ["--set", "mpc.Np=110", "--set", "mpc.R=1.0", "--set", "estimator.kind=kalman"]
    res = runner.invoke(app, ["analyze", str(urdf), "--json", *design])
    assert res.exit_code == 0, res.output
    a = json.loads(res.stdout)
    assert a["marginal"] is True or a["stable"] is False or a["growth_rate_per_s"] >= -1e-6
    res = _study(urdf, tmp_path / "run", *design)
    assert res.exit_code in (0, 1) and "Traceback" not in res.output, res.output
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert set(summary["controllers"]) == {"std", "erd"}


def test_a_fully_actuated_arm_starts_inside_its_limits(tmp_path):
    urdf = fully_actuated(tmp_path)
    robot = Robot.load(urdf)
    lo, hi = robot.position_limits()
    q0 = robot.default_q0()
    assert np.all((lo <= q0) & (q0 <= hi))  # joint_B's rest 0 is outside [0.5, 2]: the middle
    assert q0[1] == pytest.approx(1.25)
    res = _study(urdf, tmp_path / "run")
    assert "Traceback" not in res.output, res.output
    with np.load(tmp_path / "run" / "std.npz") as z:
        q_start = z["q"][0]
    assert np.all((lo <= q_start) & (q_start <= hi)), q_start
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    # whatever the outcome, it is not the start pose: no divergence at the first step
    for m in summary["controllers"].values():
        assert m["status"] == "ok" or m.get("diverged_at_s", 1.0) > 0.002, m


@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(lower=st.floats(-3.0, 2.5), width=st.floats(0.05, 3.0), y=st.tuples(st.floats(-0.35, 0.35), st.floats(-0.35, 0.35)))
def test_any_start_pose_lies_inside_the_limits_or_is_refused_naming_the_joint(tmp_path_factory, lower, width, y):
    tmp = tmp_path_factory.mktemp("lim")
    robot = Robot.load(fully_actuated(tmp, round(lower, 3), round(lower + width, 3)))
    lo, hi = robot.position_limits()
    try:
        q = robot.pose_for_output(np.array(y), robot.default_q0())
    except RobotError as exc:
        assert "\n" not in str(exc)
        assert "out of reach" in str(exc) or "outside its limits" in str(exc), exc
        return
    assert np.all((lo - 1e-12 <= q) & (q <= hi + 1e-12)), (q, lo, hi)
    np.testing.assert_allclose(robot.outputs(q), y, atol=1e-9)


def test_a_mimic_joint_is_refused_naming_it(tmp_path):
    urdf = _write(tmp_path, "mimic", URDF.replace(
        PASSIVE_LIMIT, PASSIVE_LIMIT + '\n    <mimic joint="joint_A" multiplier="1.0" offset="0"/>'), SIDECAR)
    for cmd in (["info", str(urdf)], ["study", str(urdf), "--no-record"]):
        _one_line_error(runner.invoke(app, cmd), "joint 'joint_B' mimics joint 'joint_A'", "<mimic>")


def test_a_spring_rest_or_a_q0_outside_the_limits_is_refused_naming_the_joint(tmp_path):
    narrow = URDF.replace(PASSIVE_LIMIT, '<limit lower="-0.5" upper="0.5" effort="0" velocity="50"/>')
    urdf = _write(tmp_path, "rest", narrow, SIDECAR.replace("rest = 0.0", "rest = 1.0"))
    _one_line_error(runner.invoke(app, ["info", str(urdf)]), "joints.joint_B.rest = 1", "outside the joint's limits")
    urdf = _write(tmp_path, "q0", narrow, SIDECAR.replace("q0 = [0.0, 0.0]", "q0 = [0.0, 0.9]"))
    _one_line_error(runner.invoke(app, ["info", str(urdf)]), "linearization.q0 puts joint 'joint_B' at 0.9")
