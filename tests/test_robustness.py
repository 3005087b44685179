"""Issue 10: every bad input is one clear error, nothing hangs, no run is lost or written
outside its directory. Property-based tests (hypothesis) over the sidecar, the study
sections and --set; fault injection on run directories (kill, bad rerun, two at once)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.errors import MbctlError
from mbctl.robot import Robot
from mbctl.study import run_study, study_from_dict

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = ROOT / "robots" / "twolink.urdf"
runner = CliRunner()
FAST = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# Values a careless or hostile user may type: NaN, inf, huge, negative, wrong types, empty lists.
values = st.one_of(
    st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.just(1e300), st.just(-1e300),
    st.just(10**15), st.just(-1), st.just(0), st.just(0.0), st.just(True), st.just(""),
    st.just("x"), st.just([]), st.just([math.nan]), st.just([1.0, 2.0, 3.0]), st.just({}),
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-1000, 1000),
)


def _errors(stderr: str) -> str:
    """stderr without the pre-flight warnings, which come on lines of their own."""
    return "\n".join(l for l in stderr.strip().splitlines() if not l.startswith("mbctl: warning: "))


def _one_line_error(res, *needles):
    assert res.exit_code not in (0, None), res.output
    err = _errors(res.stderr)
    assert err.count("\n") == 0, err
    assert err.startswith("mbctl: error: "), err
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in err, err


def _tiny(extra: dict | None = None) -> dict:
    raw = {"study": {"robot": str(TWOLINK), "duration": 0.05, "controllers": ["std"]},
           "reference": {"start": 0.0, "stop": 0.002, "move_time": 0.05, "rest_time": 0.0}}
    for dotted, value in (extra or {}).items():
        section, key = dotted.split(".")
        raw.setdefault(section, {})[key] = value
    return raw


def _run_or_mbctl_error(raw: dict, tmp: Path) -> None:
    """The outcome must be a run or an MbctlError: nothing else escapes."""
    try:
        config = study_from_dict(raw, None)
        run_study(config, out_dir=tmp / "run", record=False)
    except MbctlError as exc:
        assert "\n" not in str(exc)


# ------------------------------------------------------------------ property-based
STUDY_KEYS = [
    "mpc.Np", "mpc.Nc", "mpc.Q", "mpc.R", "mpc.S", "mpc.u_max", "mpc.u_min", "mpc.eps_abs",
    "mpc.max_iter", "mpc.output", "erd.ns", "erd.rcond", "erd.window_start", "plant.substeps",
    "plant.actuator_tau", "plant.payload_delta", "plant.payload_scale", "plant.stiffness_scale",
    "sensors.encoder_ppr", "sensors.angle_noise", "sensors.speed_filter_hz", "sensors.seed",
    "estimator.kind", "estimator.accel_noise", "record.horizon_every", "study.ts",
    "study.duration", "study.q0", "study.name", "reference.start", "reference.move_time",
    "reference.kind", "bench2.band", "mpc.bogus",
]


@FAST
@given(key=st.sampled_from(STUDY_KEYS), value=values)
def test_any_study_value_ends_in_a_run_or_an_mbctl_error(key, value, tmp_path_factory):
    _run_or_mbctl_error(_tiny({key: value}), tmp_path_factory.mktemp("h"))


@FAST
@given(key=st.sampled_from(STUDY_KEYS), text=st.sampled_from(
    ["nan", "inf", "-inf", "1e300", "-1", "0", "[]", "[nan]", "true", "'x'", "1e400", "[1, 2]", "{}"]))
def test_any_set_value_ends_in_a_run_or_a_one_line_error(key, text, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("s")
    study = tmp / "s.toml"
    study.write_text(json_to_toml(_tiny()))
    res = runner.invoke(app, ["study", str(study), "--set", f"{key}={text}", "--no-record", "-q",
                              "--out", str(tmp / "run")])
    if res.exit_code == 0:
        assert (tmp / "run" / "summary.json").is_file()
    elif res.exit_code == 1 and "diverged" in res.stderr:
        assert (tmp / "run" / "summary.json").is_file()  # a complete outcome
    else:
        _one_line_error(res)


SIDECAR_KEYS = ["joints.joint_A.armature", "joints.joint_A.damping", "joints.joint_A.effort",
                "joints.joint_B.stiffness", "joints.joint_B.rest", "joints.joint_B.actuated",
                "joints.joint_B.bogus", "output.frames", "output.axes", "linearization.q0"]


@FAST
@given(key=st.sampled_from(SIDECAR_KEYS), value=values)
def test_any_sidecar_value_ends_in_a_run_or_an_mbctl_error(key, value, tmp_path_factory):
    from mbctl._util import tomllib

    tmp = tmp_path_factory.mktemp("c")
    raw = tomllib.loads((ROOT / "robots" / "twolink.toml").read_text())
    *path, last = key.split(".")
    table = raw
    for part in path:
        table = table[part]
    table[last] = value
    (tmp / "arm.urdf").write_text(TWOLINK.read_text())
    try:
        (tmp / "arm.toml").write_text(json_to_toml(raw))
    except ValueError:  # a value TOML cannot hold (an empty table inside a list...)
        return
    study = _tiny()
    study["study"]["robot"] = str(tmp / "arm.urdf")
    _run_or_mbctl_error(study, tmp)


def json_to_toml(d: dict, prefix: str = "") -> str:
    """A TOML writer for the nested tables of these tests (nan and inf included)."""
    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, dict):
            if v:
                raise ValueError("inline table")
            return "{}"
        raise ValueError(v)

    lines, tables = [], []
    for k, v in d.items():
        (tables if isinstance(v, dict) and v else lines).append((k, v))
    out = [f"{k} = {fmt(v)}" for k, v in lines]
    for k, v in tables:
        name = f"{prefix}{k}"
        scalars = {a: b for a, b in v.items() if not (isinstance(b, dict) and b)}
        out.append(f"\n[{name}]")
        out += [f"{a} = {fmt(b)}" for a, b in scalars.items()]
        sub = {a: b for a, b in v.items() if isinstance(b, dict) and b}
        if sub:
            out.append(json_to_toml(sub, f"{name}."))
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------ named cases
@pytest.mark.parametrize("key,value,needle", [
    ("mpc.u_max", "nan", "mpc.u_max = nan"),
    ("plant.actuator_tau", "nan", "plant.actuator_tau = nan"),
    ("mpc.R", "nan", "mpc.R = nan"),
    ("study.ts", "inf", "study.ts = inf"),
    ("mpc.Q", "[]", "mpc.Q = []"),
    ("study.name", "'../../x'", "study.name = '../../x'"),
    ("study.name", "'/tmp/x'", "study.name = '/tmp/x'"),
    ("mpc.Np", "100000", "memory"),
    ("study.duration", "1e7", "control steps"),
    ("plant.substeps", "100000000", "RK4 steps"),
])
def test_bad_values_are_one_line_errors_naming_the_key(tmp_path, key, value, needle):
    study = tmp_path / "s.toml"
    study.write_text(json_to_toml(_tiny({"study.controllers": ["preview"]})))
    t0 = time.perf_counter()
    res = runner.invoke(app, ["study", str(study), "--set", f"{key}={value}", "--no-record",
                              "--out", str(tmp_path / "run")])
    _one_line_error(res, needle)
    assert time.perf_counter() - t0 < 10  # refused up front, not after the work
    assert not (tmp_path / "run").exists() and not (tmp_path / "x").exists()


def test_numeric_cli_options_must_be_finite():
    for args, needle in ((["--at", "nan,0"], "--at"), (["--ts", "inf"], "--ts"), (["--ts", "nan"], "--ts")):
        _one_line_error(runner.invoke(app, ["linearize", str(TWOLINK), *args]), needle)
    _one_line_error(runner.invoke(app, ["info", str(TWOLINK), "--ts", "nan"]), "--ts")


def _urdf_with(tmp_path, old: str, new: str, sidecar_old: str = "", sidecar_new: str = "") -> Path:
    urdf = tmp_path / "arm.urdf"
    text = TWOLINK.read_text()
    assert old in text
    urdf.write_text(text.replace(old, new))
    # the copy keeps the paper's default study (its [defaults] path is relative)
    side = (ROOT / "robots" / "twolink.toml").read_text().replace('"../studies/', f'"{ROOT}/studies/')
    (tmp_path / "arm.toml").write_text(side.replace(sidecar_old, sidecar_new) if sidecar_old else side)
    return urdf


@pytest.mark.parametrize("old,new,needle", [
    ('<mass value="0.021"/>', '<mass value="-0.021"/>', "link 'link2' has mass -0.021"),
    ('<mass value="0.050"/>', '<mass value="nan"/>', "not a valid URDF"),
    ('<mass value="0.250"/>', '<mass value="-1"/>', "link 'tip' has mass -1"),
])
def test_physically_invalid_links_name_the_link(tmp_path, old, new, needle):
    with pytest.raises(MbctlError, match=needle.replace("(", r"\(")):
        Robot.load(_urdf_with(tmp_path, old, new))


def test_a_massless_moving_body_names_its_link(tmp_path):
    urdf = _urdf_with(tmp_path, '<mass value="0.021"/>', '<mass value="0"/>')
    urdf.write_text(urdf.read_text().replace('<mass value="0.250"/>', '<mass value="0"/>'))
    with pytest.raises(MbctlError, match=r"link 'link2', moved by joint 'joint_B', has mass 0"):
        Robot.load(urdf)


def test_a_singular_mass_matrix_names_the_joint(tmp_path):
    # link 1: its mass on the axis and no rotational inertia, and no rotor inertia: M11 = 0
    # when the rest of the arm is massless about joint_A... here the whole arm lies on the axis.
    urdf = _urdf_with(tmp_path, '<origin xyz="0 0.085 0" rpy="0 0 0"/>\n      <mass value="0.050"/>',
                      '<origin xyz="0 0 0" rpy="0 0 0"/>\n      <mass value="0.050"/>',
                      "armature = 2.7e-5", "armature = 0.0")
    text = urdf.read_text().replace('izz="1.2041666666666667e-04"', 'izz="0"')
    text = text.replace('<origin xyz="0 0.170 0" rpy="0 0 0"/>', '<origin xyz="0 0 0" rpy="0 0 0"/>')
    text = text.replace('<origin xyz="0 0.0775 0" rpy="0 0 0"/>', '<origin xyz="0 0 0" rpy="0 0 0"/>')
    text = text.replace('izz="4.204375e-05"', 'izz="0"')
    text = text.replace('<origin xyz="0 0.155 0" rpy="0 0 0"/>', '<origin xyz="0 0 0" rpy="0 0 0"/>')
    urdf.write_text(text)
    with pytest.raises(MbctlError, match=r"mass matrix is singular.*joint_A"):
        Robot.load(urdf)


def test_payload_scale_uses_the_output_links_mass_from_pinocchio():
    """The tip link (0.250 kg, on a fixed joint) scaled by 0.8 is the same model as a
    payload_delta of -0.05 kg, and the body of joint_B loses exactly that."""
    nominal = Robot.load(TWOLINK)
    scaled = Robot.load(TWOLINK, payload_scale=0.8)
    delta = Robot.load(TWOLINK, payload_delta=-0.05)
    m = lambda r: r.model.inertias[2].mass
    assert m(nominal) == pytest.approx(0.271) and m(scaled) == pytest.approx(0.271 - 0.05)
    import numpy as np
    q = [0.3, -0.2]
    np.testing.assert_allclose(scaled.mass_matrix(q), delta.mass_matrix(q), rtol=1e-14)


def test_stiffness_so_high_that_substeps_explode_is_refused_fast(tmp_path):
    urdf = _urdf_with(tmp_path, "<robot", "<robot", "stiffness = 0.1772", "stiffness = 1e300")
    t0 = time.perf_counter()
    res = runner.invoke(app, ["study", str(urdf), "--set", "study.duration=0.05", "--no-record",
                              "--out", str(tmp_path / "run")])
    _one_line_error(res, "RK4 steps")
    assert time.perf_counter() - t0 < 20


def test_upper_case_toml_is_a_study_file(tmp_path):
    study = tmp_path / "x.TOML"
    study.write_text(json_to_toml(_tiny()))
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output


def test_not_an_equilibrium_advises_an_option_that_exists(tmp_path):
    urdf = _urdf_with(tmp_path, "<robot", "<robot")
    urdf.write_text(urdf.read_text().replace('<axis xyz="0 0 1"/>', '<axis xyz="1 0 0"/>'))
    res = runner.invoke(app, ["study", str(urdf), "--set", "study.q0=[0.0, 0.0]", "--no-record",
                              "--out", str(tmp_path / "r")])
    _one_line_error(res, "study.q0", "--find-equilibrium", "study.find_equilibrium = true")
    # and the advice works where it points
    ok = runner.invoke(app, ["linearize", str(urdf), "--at", "0,0", "--find-equilibrium"])
    assert ok.exit_code == 0, ok.output
    ok = runner.invoke(app, ["info", str(urdf), "--find-equilibrium"])
    assert ok.exit_code == 0, ok.output


# ------------------------------------------------------------------ run directories
def _finished_run(tmp_path) -> tuple[Path, Path, dict]:
    study = tmp_path / "s.toml"
    study.write_text(json_to_toml(_tiny()))
    out = tmp_path / "runs" / "x"
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return study, out, _digest(out)


def _digest(d: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}


def _mbctl(*args, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "mbctl.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for_staging(parent: Path, timeout=60.0, holding: str = "") -> None:
    """Until the run's staging directory exists (and holds the file ``holding``, if given)."""
    t0 = time.perf_counter()
    while not [d for d in parent.glob(".x.tmp-*") if not holding or (d / holding).is_file()]:
        assert time.perf_counter() - t0 < timeout, f"the run never started{' ' + holding if holding else ''}"
        time.sleep(0.02)


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background shell may have ignored it


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_a_kill_in_the_middle_of_a_run_keeps_the_finished_run(tmp_path, sig):
    study, out, before = _finished_run(tmp_path)
    # two controllers: std's summary in the staging directory is the marker that the run is
    # in its simulation loop (preview's), not setting up (a time to wait is not, under load)
    proc = _mbctl("study", study, "--set", "study.duration=8", "--set", "study.controllers=['std','preview']",
                  "--no-record", "-q", "--out", out, preexec_fn=_default_sigint)
    _wait_for_staging(out.parent, holding="summary.json")  # written once std has finished
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0, "preview's run ended before the signal came"
    partial = out.parent / "x.partial"
    if sig == signal.SIGINT:
        assert proc.returncode == 130
        # the finished run is unchanged, and the controller that finished is kept beside it
        partial = out.parent / "x.partial"
        assert _errors(err) == (f"mbctl: interrupted; {out} is unchanged; 1 finished controller (std), "
                                f"kept in {partial}, marked unfinished")
        assert (partial / "std.npz").is_file() and not (partial / "preview.npz").exists()
        kept = json.loads((partial / "summary.json").read_text())
        assert kept["complete"] is False and list(kept["controllers"]) == ["std"]
        assert not list(out.parent.glob(".x.tmp-*"))  # cleaned up on the way out
    else:
        assert proc.returncode == -signal.SIGKILL
    assert _digest(out) == before
    # the next run keeps what a killed run finished (x.partial) and removes the rest, and
    # replaces the directory as a whole
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(out),
                              "--set", "sensors.seed=1"])
    assert res.exit_code == 0, res.output
    assert not list(out.parent.glob(".x.tmp-*"))
    assert set(_digest(out)) == set(before) and _digest(out) != before
    # what the interrupted or killed run finished is in x.partial (a killed one's: kept by this run)
    kept = json.loads((out.parent / "x.partial" / "summary.json").read_text())
    assert kept["complete"] is False and list(kept["controllers"]) == ["std"] and kept["unfinished"] == ["preview"]


def test_a_rerun_with_bad_input_keeps_the_finished_run(tmp_path):
    study, out, before = _finished_run(tmp_path)
    for bad in ("mpc.R=nan", "mpc.Np=0", "study.robot='nope.urdf'", "plant.substeps=100000000"):
        res = runner.invoke(app, ["study", str(study), "--set", bad, "--no-record", "--out", str(out)])
        _one_line_error(res)
        assert _digest(out) == before, bad


def test_a_failing_write_keeps_the_finished_run(tmp_path):
    """A write that fails half-way (here: a file-size limit, as a full disk would)."""
    study, out, before = _finished_run(tmp_path)

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    proc = _mbctl("study", study, "--set", "study.duration=1", "--no-record", "-q", "--out", out,
                  preexec_fn=limit)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    err = _errors(err)
    assert err.count("\n") == 0 and err.startswith("mbctl: error: ") and "cannot write" in err, err
    assert _digest(out) == before
    assert not list(out.parent.glob(".x.tmp-*"))


def test_two_concurrent_runs_into_one_directory(tmp_path):
    study, out, before = _finished_run(tmp_path)
    first = _mbctl("study", study, "--set", "study.duration=10", "--no-record", "-q", "--out", out)
    _wait_for_staging(out.parent)
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(out)])
    _one_line_error(res, "another mbctl run is writing this directory")
    assert _digest(out) == before  # still the earlier run while the first one runs
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_steps"] == 10000  # the first run's outcome, whole
    assert set(_digest(out)) == set(before)


def _a_file(t: Path) -> Path:
    (t / "f").write_text("x")
    return t / "f"


def _under_a_file(t: Path) -> Path:
    return _a_file(t) / "sub"


def _foreign_directory(t: Path) -> Path:
    (t / "mine").mkdir()
    (t / "mine" / "notes.txt").write_text("x")
    return t / "mine"


@pytest.mark.parametrize("make,needle", [
    (_a_file, "is a file"),
    (_under_a_file, "which is a file"),
    (lambda t: Path("/proc/mbctl-run"), "kernel file system"),
    (_foreign_directory, "not a run directory"),
])
def test_file_system_problems_are_one_line(tmp_path, make, needle):
    target = make(tmp_path)
    res = runner.invoke(app, ["study", str(TWOLINK), "--set", "study.duration=0.05", "--no-record",
                              "--out", str(target)])
    _one_line_error(res, needle)
    if (tmp_path / "mine").exists():
        assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]


def test_report_reads_only_inside_the_run_directory(tmp_path):
    _, out, _ = _finished_run(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    (other / "std.npz").write_bytes((out / "std.npz").read_bytes())
    summary = json.loads((out / "summary.json").read_text())
    summary["controllers"] = {"../other/std": summary["controllers"]["std"]}
    (out / "summary.json").write_text(json.dumps(summary))
    _one_line_error(runner.invoke(app, ["report", str(out)]), "not a plain name")
    # a link to a file elsewhere is refused as well
    summary["controllers"] = {"ln": summary["controllers"]["../other/std"]}
    (out / "summary.json").write_text(json.dumps(summary))
    (out / "ln.npz").symlink_to(other / "std.npz")
    _one_line_error(runner.invoke(app, ["report", str(out)]), "outside the run directory")
