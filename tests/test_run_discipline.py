"""Issue 20, items 1, 5 and 6, and issue 17's interrupted study: one run-directory
discipline for study, sweep, tune and report (kinds, atomic replace, lock, partial
results kept), readers that check every field before they write, and plans that make
sense or are refused in one line."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.errors import ConfigError
from mbctl.rundir import RunDirectory, RunDirectoryError
from mbctl.sweep import MAX_CASES, parse_perturb, parse_vary, plan_sweep

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = ROOT / "robots" / "twolink.urdf"
runner = CliRunner()
FAST = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _one_line_error(res, *needles):
    assert res.exit_code not in (0, None), res.output
    err = [ln for ln in res.stderr.splitlines() if not ln.startswith(("mbctl: warning: ", "mbctl: note: "))]
    assert len(err) == 1 and err[0].startswith("mbctl: error: "), res.stderr
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


def _digest(d: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "a folder"
            for p in sorted(d.iterdir())}


def _study_file(tmp: Path, controllers=("std",), duration=0.05) -> Path:
    study = tmp / "s.toml"
    study.write_text(f'[study]\nrobot = "{TWOLINK}"\nduration = {duration}\ncontrollers = {json.dumps(list(controllers))}\n'
                     '[reference]\nstart = 0.0\nstop = 0.002\nmove_time = 0.05\nrest_time = 0.0\n')
    return study


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished study run (std and erd, with a report), copied by each test that changes it."""
    tmp = tmp_path_factory.mktemp("finished")
    out = tmp / "run"
    res = runner.invoke(app, ["study", str(_study_file(tmp, ("std", "erd"))), "--no-record", "-q", "--out",
                              str(out), "--report"])
    assert res.exit_code == 0, res.output
    return out


def _copy(run: Path, tmp: Path) -> Path:
    import shutil

    out = tmp / "run"
    shutil.copytree(run, out)
    return out


# ------------------------------------------------------------------ kinds
def test_sweep_and_tune_refuse_a_study_run_and_leave_it_whole(finished, tmp_path):
    out = _copy(finished, tmp_path)
    before = _digest(out)
    study = _study_file(tmp_path)
    res = runner.invoke(app, ["sweep", str(study), "--vary", "mpc.Np=30,40", "--out", str(out)])
    _one_line_error(res, "holds a study run (summary.json)", "a sweep writes a directory of its own")
    res = runner.invoke(app, ["tune", str(study), "--out", str(out)])
    _one_line_error(res, "holds a study run (summary.json)", "a tune writes a directory of its own")
    assert _digest(out) == before
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output  # still a study run that a study replaces


def test_a_user_s_own_files_are_never_overwritten(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "sweep.csv").write_text("my,own\n1,2\n")
    (mine / "candidates.csv").write_text("who,what\n")
    study = _study_file(tmp_path)
    _one_line_error(runner.invoke(app, ["sweep", str(study), "--vary", "mpc.Np=30,40", "--out", str(mine)]),
                    "is not a run directory")
    _one_line_error(runner.invoke(app, ["tune", str(study), "--out", str(mine)]), "is not a run directory")
    (mine / "candidates.csv").unlink()
    _one_line_error(runner.invoke(app, ["sweep", str(study), "--vary", "mpc.Np=30,40", "--out", str(mine)]),
                    "is not a sweep run directory (it has no sweep.json)")
    assert (mine / "sweep.csv").read_text() == "my,own\n1,2\n"
    # a folder of pictures is not a study run either (it used to be: only suffixes were checked)
    pics = tmp_path / "pics"
    pics.mkdir()
    (pics / "holiday.png").write_bytes(b"\x89PNG")
    _one_line_error(runner.invoke(app, ["study", str(study), "--no-record", "--out", str(pics)]),
                    "is not a study run directory (it has no summary.json)")
    assert (pics / "holiday.png").read_bytes() == b"\x89PNG"


def test_a_run_of_an_older_mbctl_is_recognised_by_its_header(tmp_path):
    old = tmp_path / "old-sweep"
    old.mkdir()
    (old / "sweep.csv").write_text("case,plant.payload_scale,controller,status\n")
    (old / "sweep.png").write_bytes(b"x")
    rd = RunDirectory(old, "sweep")
    rd.check()  # accepted: replaced as a whole by the next sweep
    assert rd.had_run


def test_a_new_result_replaces_the_earlier_one_as_a_whole(tmp_path):
    """A tune that finds nothing writes no tuned.toml: none of the earlier tune's is left."""
    out = tmp_path / "t"
    for files in ({"tune.json": "{}", "candidates.csv": "id,source\n", "tuned.toml": "x", "pareto.png": "p"},
                  {"tune.json": "{}", "candidates.csv": "id,source\n2\n"}):
        rd = RunDirectory(out, "tune")
        rd.check()
        with rd:
            staging = rd.open()
            for name, text in files.items():
                (staging / name).write_text(text)
            rd.commit()
    assert sorted(p.name for p in out.iterdir()) == ["candidates.csv", "tune.json"]
    assert not list(tmp_path.glob(".t.tmp-*"))


def test_a_failing_command_leaves_the_earlier_result_and_nothing_of_its_own(tmp_path):
    out = tmp_path / "t"
    rd = RunDirectory(out, "sweep")
    with rd:
        (rd.open() / "sweep.json").write_text('{"kind": "sweep", "complete": true}')
        rd.commit()
    before = _digest(out)
    with pytest.raises(RuntimeError):
        with RunDirectory(out, "sweep") as rd:
            (rd.open() / "sweep.csv").write_text("half")
            raise RuntimeError("a fault half-way")
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".t.lock", "t"]


# ------------------------------------------------------------------ report
def test_report_writes_under_the_lock_into_a_copy(finished, tmp_path):
    out = _copy(finished, tmp_path)
    npz_before = {p.name: p.read_bytes() for p in out.glob("*.npz")}
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    assert {p.name: p.read_bytes() for p in out.glob("*.npz")} == npz_before
    assert (out / "report.md").is_file() and not list(tmp_path.glob(".run.tmp-*"))
    # a second command holding the run's lock (a study writing it) makes report wait its turn
    holder = RunDirectory(out, "study")
    holder.check()
    with holder:
        holder.open()
        _one_line_error(runner.invoke(app, ["report", str(out)]), "another mbctl run is writing this directory")


def test_a_report_that_fails_half_way_leaves_the_run_whole(finished, tmp_path, monkeypatch):
    out = _copy(finished, tmp_path)
    before = _digest(out)
    import mbctl.report as report

    def broken(run, path):
        path.write_bytes(b"half a figure")
        raise ConfigError("the disk is full (a test)")

    monkeypatch.setattr(report, "plot_torque", broken)
    _one_line_error(runner.invoke(app, ["report", str(out)]), "the disk is full")
    assert _digest(out) == before
    assert not list(tmp_path.glob(".run.tmp-*"))


def _damage(out: Path, summary=None, arrays=None, name="std", files=None):
    if files is not None:
        files(out)
    if summary is not None:
        s = json.loads((out / "summary.json").read_text())
        summary(s)
        (out / "summary.json").write_text(json.dumps(s))
    if arrays is not None:
        with np.load(out / f"{name}.npz") as z:
            data = {k: z[k] for k in z.files}
        arrays(data)
        with open(out / f"{name}.npz", "wb") as fh:
            np.savez(fh, **data)


DAMAGES = [
    (dict(summary=lambda s: s.update(n_steps="many")), "summary.json n_steps = 'many'; expected an integer"),
    (dict(summary=lambda s: s.update(ts=-1)), "summary.json ts = -1; expected a finite number > 0"),
    (dict(summary=lambda s: s.update(analysis={"hints": "use kalman"})), "summary.json analysis.hints"),
    (dict(summary=lambda s: s.update(analysis={"stable": "yes"})), "analysis.stable = 'yes'; expected true or false"),
    (dict(summary=lambda s: s["controllers"].update({"x" * 300: s["controllers"]["std"]})),
     "of 300 characters; expected at most 200 bytes"),
    (dict(summary=lambda s: s["controllers"].update({"a\nb": s["controllers"]["std"]})), "control character"),
    (dict(summary=lambda s: s["controllers"]["std"].update(e_rms_mm=[1, 2])), "controllers.std.e_rms_mm = [1, 2]"),
    (dict(summary=lambda s: s.update(controllers={})), "lists no controllers"),
    (dict(arrays=lambda d: d.update(t=d["t"][:-5])), "std.npz r has 50 rows; t has 45"),
    (dict(arrays=lambda d: d.update(r=np.zeros((50, 1, 2)))), "std.npz r has shape (50, 1, 2)"),
    (dict(arrays=lambda d: d.update(y=np.array(["a"] * 50))), "std.npz y has shape (50,) and dtype <U1"),
    (dict(arrays=lambda d: d.update(passive=np.array([7]))), "std.npz passive [7] names joints outside"),
    (dict(arrays=lambda d: d.update(tau=np.zeros((50, 3)))), "erd.npz has 1 inputs; std.npz has 3"),
]


def _replace_by_a_folder(path: Path) -> None:
    path.unlink()
    path.mkdir()


# Issue 20's second set: other damaged fields of the same kinds (types, shapes, names)
DAMAGES_2 = [
    (dict(summary=lambda s: s.update(controllers=["std", "erd"])),
     'controllers = ["std", "erd"]; expected an object of controller name -> metrics'),
    (dict(summary=lambda s: s["controllers"]["std"].update(status=3)), "controllers.std.status = 3; expected a string"),
    (dict(summary=lambda s: s.update(analysis={"status": 5})), 'analysis.status = 5; expected "stable", "marginal"'),
    (dict(summary=lambda s: s.update(study="\u202eevil")), "summary.json study = '\\u202eevil'; expected a printable"),
    (dict(summary=lambda s: s["controllers"]["std"].update(rest_s="long")), "controllers.std.rest_s = 'long'"),
    (dict(summary=lambda s: s["controllers"]["std"].update(passive_swing_rad="x")), "passive_swing_rad = 'x'"),
    (dict(summary=lambda s: s.update(effort_units=["N m", "N"])), "effort_units has 2 units; the run has 1 inputs"),
    (dict(summary=lambda s: s.update(joint_units="rad")), "summary.json joint_units = 'rad'"),
    (dict(arrays=lambda d: d["t"].__setitem__(3, np.nan)), "std.npz t is not finite and increasing"),
    (dict(arrays=lambda d: d.update(t=d["t"][::-1].copy())), "std.npz t is not finite and increasing"),
    (dict(arrays=lambda d: d.update(band=np.array([np.nan, 1.0]))), "std.npz band has 2 values; expected one"),
    (dict(arrays=lambda d: d.update(joint_names=np.array(["a"]))), "std.npz joint_names has 1 names; q has 2"),
    (dict(files=lambda out: _replace_by_a_folder(out / "std.npz")), "std.npz is not a file"),
    (dict(files=lambda out: _replace_by_a_folder(out / "summary.json")), "summary.json is not a file"),
]


@pytest.mark.parametrize("damage, needle", DAMAGES)
def test_report_and_view_refuse_a_damaged_run_naming_the_field_before_writing(finished, tmp_path, damage, needle):
    out = _copy(finished, tmp_path)
    _damage(out, **damage)
    before = _digest(out)
    for cmd in ("report", "view"):
        _one_line_error(runner.invoke(app, [cmd, str(out)]), str(out), needle)
        assert _digest(out) == before, cmd


@pytest.mark.parametrize("damage, needle", DAMAGES_2)
def test_report_and_view_refuse_a_second_set_of_damages(finished, tmp_path, damage, needle):
    test_report_and_view_refuse_a_damaged_run_naming_the_field_before_writing(finished, tmp_path, damage, needle)


def test_a_run_with_no_step_and_a_rest_window_is_reported(finished, tmp_path):
    """Every controller failed before its first step (t empty), yet the metrics name a
    rest window: the report is written, no traceback (it was an IndexError)."""
    out = _copy(finished, tmp_path)
    for name in ("std", "erd"):
        _damage(out, arrays=lambda d: d.update({k: d[k][:0] for k in ("t", "r", "y", "tau", "q", "y_meas", "u_cmd",
                                                                         "q_meas", "v", "v_est")}), name=name)
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert (out / "report.md").is_file()


json_values = st.one_of(st.none(), st.booleans(), st.integers(-3, 10**6), st.floats(allow_nan=False),
                        st.text(max_size=5), st.lists(st.integers(), max_size=2), st.just({}))


@FAST
@given(key=st.sampled_from(["study", "source", "robot", "n_steps", "ts", "analysis", "complete", "unfinished"]),
       value=json_values)
def test_any_summary_value_is_a_report_or_a_one_line_refusal_that_writes_nothing(finished, tmp_path_factory,
                                                                                 key, value):
    out = _copy(finished, tmp_path_factory.mktemp("h"))
    _damage(out, summary=lambda s: s.update({key: value}))
    before = _digest(out)
    res = runner.invoke(app, ["report", str(out)])
    assert "Traceback" not in res.output, res.output
    if res.exit_code != 0:
        _one_line_error(res, f"summary.json {key}")
        assert _digest(out) == before


def test_view_refuses_recordings_that_are_not_whole(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "run"
    res = runner.invoke(app, ["study", str(_study_file(tmp_path)), "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output
    good = (out / "std.rrd").read_bytes()
    (out / "std.rrd").write_bytes(good[: len(good) // 2])
    _one_line_error(runner.invoke(app, ["view", str(out)]), "std.rrd: not a readable Rerun recording", "truncated")
    (out / "std.rrd").write_bytes(b"GARBAGE" * 100)
    _one_line_error(runner.invoke(app, ["view", str(out)]), "std.rrd: not a readable Rerun recording")
    (out / "std.rrd").write_bytes(good)
    _one_line_error(runner.invoke(app, ["view", str(out)]), "no display")  # whole again: only the display lacks
    _one_line_error(runner.invoke(app, ["view", str(out), "--ctrl", "nope"]), "no controller 'nope' in this run")


def test_spawn_without_recordings_says_so(tmp_path):
    res = runner.invoke(app, ["study", str(_study_file(tmp_path)), "-q", "--no-record", "--spawn",
                              "--out", str(tmp_path / "r")])
    _one_line_error(res, "--spawn: this run wrote no recordings")


def test_a_symlink_loop_is_named(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    _one_line_error(runner.invoke(app, ["report", str(loop)]), "cannot read it")
    _one_line_error(runner.invoke(app, ["study", str(_study_file(tmp_path)), "--no-record",
                                        "--out", str(loop / "x")]), "symbolic link loop")


@pytest.mark.parametrize("target", ["nowhere", "a_file", "a_run"])
def test_an_out_that_is_a_symbolic_link_is_refused_and_left_as_it_is(finished, tmp_path, target):
    """Issue 20's second set: --out (or report's run) a symbolic link, dangling, to a file
    or to a run: a run replaces its directory as a whole, which would have replaced the
    link (a dangling one was replaced by a new run without a word)."""
    link = tmp_path / "link"
    to = {"nowhere": tmp_path / "missing" / "x", "a_file": _study_file(tmp_path), "a_run": finished}[target]
    link.symlink_to(to)
    for args in (["study", str(_study_file(tmp_path)), "--no-record", "-q", "--out", str(link)],
                 ["sweep", str(_study_file(tmp_path)), "--vary", "plant.payload_scale=1", "--out", str(link)],
                 ["tune", str(_study_file(tmp_path)), "--out", str(link)],
                 *([["report", str(link)]] if target == "a_run" else [])):
        _one_line_error(runner.invoke(app, args), f"{link}: is a symbolic link (to {to}", "choose a directory")
        assert link.is_symlink() and os.readlink(link) == str(to)
    assert not (tmp_path / "missing").exists()


def test_report_on_a_sweep_run_says_what_it_holds(tmp_path):
    out = tmp_path / "sw"
    out.mkdir()
    (out / "sweep.json").write_text('{"kind": "sweep", "complete": true}')
    _one_line_error(runner.invoke(app, ["report", str(out)]), "it holds a sweep run (sweep.json), not a study's")


# ------------------------------------------------------------------ interrupted studies (issue 17)
def _mbctl(*args, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "mbctl.cli", *map(str, args)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def _after_first_controller(out: Path, proc, timeout=120.0) -> None:
    """Wait until the first controller of the run has finished (its partial summary)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        for summary in out.parent.glob(f".{out.name}.tmp-*/summary.json"):
            try:
                if "std" in json.loads(summary.read_text())["controllers"]:
                    return
            except (OSError, ValueError, KeyError):
                pass
        time.sleep(0.02)
    raise AssertionError("the first controller never finished")


LONG = ["--set", "study.duration=12", "--set", "reference.rest_time=11.95", "--no-record", "-q",
        "--ctrl", "std", "--ctrl", "erd"]


@pytest.mark.slow
def test_an_interrupted_study_keeps_the_controllers_that_finished(tmp_path):
    study = _study_file(tmp_path)
    out = tmp_path / "runs" / "x"
    proc = _mbctl("study", study, *LONG, "--out", out)
    _after_first_controller(out, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.strip().splitlines()[-1] == (f"mbctl: interrupted; {out} is unfinished: 1 finished controller "
                                            "(std), kept there, marked unfinished")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["unfinished"] == ["erd"] and list(summary["controllers"]) == ["std"]
    assert sorted(p.name for p in out.iterdir()) == ["std.npz", "study.toml", "summary.json"]
    assert not list(out.parent.glob(".x.tmp-*"))
    res = runner.invoke(app, ["report", str(out)])  # an unfinished run is still a run: its report says so
    assert res.exit_code == 0, res.output
    assert "**unfinished**" in (out / "report.md").read_text()


@pytest.mark.slow
def test_a_killed_study_s_finished_controllers_are_kept_beside_a_finished_run(finished, tmp_path):
    out = _copy(finished, tmp_path / "runs")
    before = _digest(out)
    study = _study_file(tmp_path)
    proc = _mbctl("study", study, *LONG, "--out", out)
    _after_first_controller(out, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert _digest(out) == before and list(out.parent.glob(".run.tmp-*"))  # killed: its staging is left
    # the next run of that name keeps the killed run's finished part, and leaves no temporary
    res = runner.invoke(app, ["study", str(study), "--no-record", "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert not list(out.parent.glob(".run.tmp-*"))
    partial = out.parent / "run.partial"
    summary = json.loads((partial / "summary.json").read_text())
    assert summary["complete"] is False and list(summary["controllers"]) == ["std"]
    with np.load(partial / "std.npz") as z:
        assert z["t"].size == 12000


# ------------------------------------------------------------------ plans (item 6)
RAW = {"study": {"robot": str(TWOLINK), "duration": 0.05}, "reference": {"move_time": 0.05, "rest_time": 0.0}}


@pytest.mark.parametrize("call, needle", [
    (lambda: plan_sweep(RAW, [parse_vary("mpc.R=0.8,1.0"), parse_vary("mpc.R=1.2")]), "--vary mpc.R is given twice"),
    (lambda: plan_sweep(RAW, [], samples=3), "--samples 3 without --perturb would run 3 identical cases"),
    (lambda: parse_vary("mpc.R=,,"), "at least one value"),
    (lambda: parse_perturb("mpc.R=±inf%"), "a finite percentage"),
    (lambda: plan_sweep(RAW, [], samples=2, perturb=[parse_perturb("mpc.R=±5%"), parse_perturb("mpc.R=±9%")]),
     "--perturb mpc.R is given twice"),
    (lambda: plan_sweep(RAW, [parse_vary("mpc.R=" + ",".join(str(1 + i) for i in range(60))),
                              parse_vary("mpc.Np=" + ",".join(str(10 + i) for i in range(60)))]),
     f"the sweep has 3600 cases (more than {MAX_CASES}); add --yes"),
])
def test_plans_that_make_no_sense_are_refused(call, needle):
    with pytest.raises(ConfigError) as info:
        call()
    assert needle in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("call, needle", [  # issue 20's second set of plans
    (lambda: plan_sweep(RAW, [parse_vary("plant.payload_scale=1,1.0")]),
     "--vary plant.payload_scale: the value 1.0 is given twice (two identical cases)"),
    (lambda: plan_sweep(RAW, [parse_vary("mpc.solver=daqp,proxsuite,daqp")]), "the value 'daqp' is given twice"),
    (lambda: plan_sweep(RAW, [], samples=2, perturb=[parse_perturb("mpc.band=±10%")]),
     "--perturb mpc.band: no such study key (mpc has Np, Nc, "),
    (lambda: plan_sweep(RAW, [], samples=2, perturb=[parse_perturb("nope.x=±10%")]),
     "--perturb nope.x: no such study key (the sections are study, "),
    (lambda: plan_sweep(RAW, [], samples=2, perturb=[parse_perturb("mpc.solver=±10%")]),
     "--perturb mpc.solver = 'auto': not a number"),
    (lambda: plan_sweep(RAW, [], samples=4, perturb=[parse_perturb("study.ts=±300%")], seed=0),
     "drawn by --perturb: study.ts="),
])
def test_a_second_set_of_plans_that_make_no_sense(call, needle):
    test_plans_that_make_no_sense_are_refused(call, needle)


def test_study_ts_can_be_perturbed():
    """study.ts had been "not a numeric study key" (looked up as config.study.ts)."""
    plan = plan_sweep(RAW, [], samples=3, perturb=[parse_perturb("study.ts=±20%")], seed=2)
    assert len({c["study.ts"] for c in plan.cases}) == 3
    assert all(0.0008 <= c["study.ts"] <= 0.0012 for c in plan.cases)


def test_an_integer_key_perturbed_is_rounded_and_said_so():
    plan = plan_sweep(RAW, [], samples=6, perturb=[parse_perturb("mpc.Np=±10%")], seed=1)
    values = [c["mpc.Np"] for c in plan.cases]
    assert all(isinstance(v, int) for v in values) and all(99 <= v <= 121 for v in values)  # nominal 110
    assert plan.notes == ["--perturb mpc.Np: an integer key, each draw rounded to the nearest integer"]


def test_a_large_grid_asks_for_yes_with_its_size_and_an_estimate(tmp_path):
    study = _study_file(tmp_path)
    t0 = time.monotonic()
    res = runner.invoke(app, ["sweep", str(study), "--vary", "mpc.R=" + ",".join(str(1 + i) for i in range(900)),
                              "--vary", "mpc.Np=" + ",".join(str(10 + i) for i in range(900)),
                              "--out", str(tmp_path / "o")])
    line = _one_line_error(res, "the sweep has 810000 cases", "about", "add --yes to run it")
    assert time.monotonic() - t0 < 20 and not (tmp_path / "o").exists(), line
    # the estimate is measured on the nominal study, and says its basis (issue 20)
    m = re.search(r"(\d+) runs of (\d+) steps, about ([\d.]+) (h|min|s) on (\d+) workers \(measured here on the "
                  r"nominal study: ([\d.e-]+) ms a step of std, .*?([\d.]+) s to build a case, at load [\d.]+\)", line)
    assert m, line
    assert int(m[1]) == 810000 and float(m[6]) > 0  # one controller (std)


def test_the_estimate_scales_what_it_measured(tmp_path):
    """estimate_wall's figure is its measured step cost and build time scaled to the
    sweep: (cases x steps x step cost + builds x build time) / workers."""
    from mbctl.study import study_from_dict
    from mbctl.sweep import changes_controllers, estimate_wall

    config = study_from_dict({"study": {"robot": str(TWOLINK), "duration": 0.05}}, None)
    text = estimate_wall(config, ["std"], 10**6, False, 2)
    m = re.search(r"1000000 runs of 50 steps, about ([\d.]+) (h|min|s) on 2 workers \(measured here on the nominal "
                  r"study: ([\d.e-]+) ms a step of std, ([\d.]+) s to build on each worker", text)
    assert m, text
    seconds = float(m[1]) * {"h": 3600, "min": 60, "s": 1}[m[2]]
    expected = (10**6 * 50 * float(m[3]) * 1e-3 + 2 * float(m[4])) / 2
    assert abs(seconds - expected) <= 0.15 * expected + 60, (seconds, expected, text)
    assert [changes_controllers(k) for k in ("plant.payload_scale", "sensors.encoder_ppr", "sensors.speed_filter_hz",
                                              "mpc.Np", "study.q0")] == [False, True, False, True, True]


@pytest.mark.parametrize("option", [["--swing-bound", "inf"], ["--swing-bound", "nan"], ["--std-ratio", "-1"]])
def test_tune_bounds_must_be_finite(tmp_path, option):
    _one_line_error(runner.invoke(app, ["tune", str(_study_file(tmp_path)), *option]), option[0])


# ------------------------------------------------------------------ names
@pytest.mark.parametrize("name", ["a\nb", "a\x1b[31mb", "tab\there", "bell\a"])
def test_run_names_are_printable_and_one_line(tmp_path, name):
    res = runner.invoke(app, ["study", str(TWOLINK), "--no-record", "--set", f"study.name={json.dumps(name)}"])
    _one_line_error(res, "has a control character")


def test_a_run_name_is_kept_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["study", str(_study_file(tmp_path)), "--no-record", "-q", "--set",
                              'study.name="é r ü"'])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "runs" / "é r ü" / "summary.json").is_file()
    assert json.loads((tmp_path / "runs" / "é r ü" / "summary.json").read_text())["study"] == "é r ü"


def test_a_c_locale_and_a_non_ascii_name_is_a_clean_line_or_a_run(tmp_path):
    study = tmp_path / "u.toml"
    study.write_text(_study_file(tmp_path).read_text() + "", encoding="utf-8")
    text = study.read_text(encoding="utf-8").replace("[study]\n", '[study]\nname = "bäm"\n')
    study.write_bytes(text.encode("utf-8"))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "LC_ALL": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"}
    run = [sys.executable, "-m", "mbctl.cli", "study", str(study), "--no-record", "-q"]
    proc = subprocess.run(run, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in proc.stderr and proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1] == (
        "mbctl: error: 'runs/b\\xe4m': cannot be a file name with this locale's ascii file names; use a UTF-8 "
        "locale (LC_ALL=C.UTF-8) or PYTHONUTF8=1, or an ASCII name")
    proc = subprocess.run([*run, "--out", str(tmp_path / "ascii")], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    # printed (click writes UTF-8 to a misconfigured stream; mbctl's own lines escape), no UnicodeEncodeError
    assert "study bäm:" in proc.stdout or "study b\\xe4m:" in proc.stdout, proc.stdout


@pytest.mark.parametrize("spec", ["example-robot-data:/etc/passwd", "example-robot-data:../../../../../etc/hostname",
                                  "example-robot-data:"])
def test_example_robot_data_names_stay_inside_the_package(spec):
    _one_line_error(runner.invoke(app, ["info", spec]), "expected a path inside example-robot-data's robots/ folder")
