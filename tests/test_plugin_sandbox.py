"""Issue 20, item 4: plugins are sandboxed by contract. tests/data/badplug is a folder with
a distribution's metadata (badplug-0.1.dist-info/entry_points.txt) and plugin controllers
that break the contract in every way; with the folder on PYTHONPATH, mbctl finds them as
it finds any installed plugin. A broken step, reset or factory is that controller's failed
outcome, the plugin named; a plugin that exits or fails on import, or names no callable,
is skipped with one warning; a slow step still shows progress."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mbctl.simulate import ControllerFault, guard_step

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = ROOT / "tests" / "data" / "badplug"
TWOLINK = ROOT / "robots" / "twolink.urdf"
BROKEN = {  # entry point -> what its one warning says
    "p_notcallable": "the entry point names 42, not a factory",
    "p_importexit": "exited: sys.exit(3)",
    "p_importfails": "failed to load: ImportError: needs libfoo",
}


def _mbctl(*args, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(PLUGINS)])}
    return subprocess.run([sys.executable, "-m", "mbctl.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _warnings(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("mbctl: warning: plugin entry point")]


def _errors(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("mbctl: error: ")]


def test_broken_plugins_are_skipped_with_one_warning_each_and_stop_no_study(tmp_path):
    proc = _mbctl("study", TWOLINK, "--set", "study.duration=0.05", "--no-record", "-q", "--ctrl", "std",
                  "--out", tmp_path / "run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    warnings = _warnings(proc.stderr)
    assert len(warnings) == len(BROKEN), warnings
    for name, why in BROKEN.items():
        [line] = [w for w in warnings if f"entry point {name} =" in w]
        assert why in line and line.endswith("; it is skipped")
    assert "Traceback" not in proc.stderr
    # asking for a skipped plugin by name is one line that says why it was skipped
    proc = _mbctl("study", TWOLINK, "--no-record", "--ctrl", "p_importexit", cwd=tmp_path)
    assert proc.returncode == 1 and _errors(proc.stderr) == [
        f"mbctl: error: controller 'p_importexit': plugin entry point p_importexit = 'badplug_exit' "
        "(group mbctl.controllers) exited: sys.exit(3)"]


BAD_STEPS = {  # controller -> what its failure says (each fails at its step 5)
    "p_raises": "step 5 raised ValueError: boom",
    "p_shape": "step 5 returned shape (2,); expected (1,)",
    "p_none": "step 5 returned None",
    "p_nan": "step 5 returned [nan]; expected finite torques",
    "p_exits": "step 5 raised SystemExit (sys.exit(4))",
}


def test_a_plugin_that_breaks_its_contract_is_that_controller_s_failed_outcome(tmp_path):
    out = tmp_path / "run"
    names = ["std", *BAD_STEPS, "p_factory", "p_good"]
    args = [a for n in names for a in ("--ctrl", n)]
    proc = _mbctl("study", TWOLINK, "--set", "study.duration=0.05", "--no-record", "-q", *args, "--out", out,
                  cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    [line] = _errors(proc.stderr)
    assert line.startswith("mbctl: error: failed: ") and str(out / "summary.json") in line
    summary = json.loads((out / "summary.json").read_text())
    m = summary["controllers"]
    assert m["std"]["status"] == "ok" and m["p_good"]["status"] == "ok"  # the others are untouched
    for name, why in {**BAD_STEPS, "p_factory": "its factory raised RuntimeError: no factory today"}.items():
        assert m[name]["status"] == "failed", name
        assert m[name]["message"].startswith(f"plugin controller {name!r} (entry point {name} = 'badplug:"), m[name]
        assert why in m[name]["message"] and name in line
    with np.load(out / "p_raises.npz") as z:  # the steps before the fault are kept, and only those
        assert z["t"].shape == (5,) and np.isfinite(z["tau"]).all()
    with np.load(out / "p_factory.npz") as z:
        assert z["t"].shape == (0,)
    with np.load(out / "std.npz") as z:
        assert z["t"].shape == (50,)
    # the run is a complete run: its report is written
    proc = _mbctl("report", out, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "p_raises" in (out / "report.md").read_text()


@pytest.mark.slow
def test_a_plugin_that_breaks_its_contract_in_a_sweep_is_a_failed_row(tmp_path):
    out = tmp_path / "sweep"
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nrobot = "{TWOLINK}"\nduration = 0.05\n')
    proc = _mbctl("sweep", study, "--vary", "plant.payload_scale=0.9,1.1", "--ctrl", "std", "--ctrl",
                  "p_raises", "--workers", "1", "--out", out, cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [(r["case"], r["controller"], r["status"]) for r in rows] == [
        ("0", "std", "ok"), ("0", "p_raises", "failed"), ("1", "std", "ok"), ("1", "p_raises", "failed")]
    assert all("plugin controller 'p_raises'" in r["error"] and "raised ValueError: boom" in r["error"]
               for r in rows if r["controller"] == "p_raises")


def test_a_slow_plugin_shows_progress_every_two_seconds_off_a_terminal(tmp_path):
    """p_slow takes 0.3 s a step: 30 steps, about 9 s, with stderr a pipe."""
    t0 = time.monotonic()
    proc = _mbctl("study", TWOLINK, "--set", "study.ts=0.01", "--set", "study.duration=0.3", "--set",
                  "sensors.speed_filter_hz=20", "--no-record", "--ctrl", "p_slow", "--out", tmp_path / "run",
                  cwd=tmp_path)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip().startswith("p_slow:") and "steps" in ln]
    assert len(lines) >= 3, proc.stderr  # at least every 2 s of about 9 s
    done = [int(ln.split("(")[1].split("/")[0]) for ln in lines]
    assert done == sorted(done) and 0 < done[0] < 30  # counts that move, step by step
    assert elapsed > 9  # (30 steps of 0.3 s really ran)


def test_a_step_longer_than_the_limit_fails_naming_the_plugin(monkeypatch):
    """A step that returns, but later than the limit (before any stop reached it), fails
    too. The step's clock is made to say 1.5 s per step (the stop itself, on the real
    clock, never comes within this 0.01 s step)."""
    import threading

    ticks = iter([0.0, 1.5])
    monkeypatch.setattr(time, "perf_counter", lambda: next(ticks))

    def slow(k, q, v):
        return np.zeros(1)

    caught = []

    def in_a_worker_thread():  # as on a Dask worker: no alarm there
        step = guard_step(slow, 1, "plugin controller 'x' (module m)", limit_s=1.0)
        try:
            step(3, None, None)
        except ControllerFault as exc:
            caught.append(str(exc))

    thread = threading.Thread(target=in_a_worker_thread)
    thread.start()
    thread.join(10)
    assert len(caught) == 1
    assert re.match(r"plugin controller 'x' \(module m\): step 3 took 1\.5 s, more than the 1 s", caught[0]), caught


outputs = st.one_of(
    st.none(), st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=3),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.lists(st.floats(-1, 1), min_size=1, max_size=2), max_size=3),
    st.just(object()), st.just({"u": 1.0}),
)


@settings(max_examples=200, deadline=None)
@given(n_in=st.integers(1, 3), value=outputs)
def test_any_step_output_is_a_command_or_a_controller_fault(n_in, value):
    """Whatever a plugin's step returns: a finite float array of shape (n_in,), or a
    ControllerFault that names the plugin; nothing else gets through."""
    step = guard_step(lambda k, q, v: value, n_in, "plugin controller 'h' (module hyp)")
    try:
        u = step(0, None, None)
    except ControllerFault as exc:
        assert str(exc).startswith("plugin controller 'h' (module hyp): step 0 ")
        return
    assert isinstance(u, np.ndarray) and u.dtype == float and u.shape == (n_in,) and np.isfinite(u).all()


def _stuck(k, q, v):
    """A plugin step stuck in a loop whose own ``except Exception`` swallows errors."""
    while True:
        try:
            time.sleep(0.01)
        except Exception:
            pass


def test_a_step_that_never_returns_is_stopped_at_the_limit():
    """In the main thread a real-time alarm stops a step stuck in a loop (its own
    ``except Exception`` does not swallow it)."""
    step = guard_step(_stuck, 1, "plugin controller 's' (module m)", limit_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(ControllerFault, match=r"step 0 did not return within 0\.2 s"):
        step(0, None, None)
    assert time.monotonic() - t0 < 5
    import signal

    assert signal.getitimer(signal.ITIMER_REAL)[0] == 0 and signal.getsignal(signal.SIGALRM) == signal.SIG_DFL


def _in_a_thread(fn):
    """fn() in a thread that is not the main one (as a Dask worker's), its outcome back."""
    import threading

    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001
            out["exc"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, out


def test_a_step_that_never_returns_in_a_worker_thread_is_stopped_at_the_limit():
    """No SIGALRM outside the main thread: the watchdog raises the stop into the step's
    thread, which its own ``except Exception`` does not swallow."""
    thread, out = _in_a_thread(lambda: guard_step(_stuck, 1, "plugin controller 's' (module m)",
                                                  limit_s=0.3)(2, None, None))
    t0 = time.monotonic()
    thread.join(10)
    assert not thread.is_alive() and time.monotonic() - t0 < 5
    assert isinstance(out.get("exc"), ControllerFault), out
    assert re.match(r"plugin controller 's' \(module m\): step 2 did not return within 0\.3 s", str(out["exc"]))
    # the thread goes on without a stop left pending: mbctl's own code after the step is safe
    thread, out = _in_a_thread(lambda: [guard_step(lambda k, q, v: np.zeros(1), 1, "p", limit_s=0.3)(k, 0, 0)
                                        for k in range(3)] and time.sleep(1.5) or "fine")
    thread.join(10)
    assert out == {"value": "fine"}


def test_a_step_blocked_outside_python_is_reported_stuck_for_its_thread_to_be_abandoned():
    """A step blocked in C (a lock) cannot be stopped in its thread: stuck_call says so,
    naming the plugin, once the grace after the limit is over (a sweep's worker then gives
    the thread up and is restarted)."""
    import threading

    from mbctl.simulate import stuck_call

    release = threading.Event()

    def blocked(k, q, v):
        release.wait()
        return np.zeros(1)

    thread, out = _in_a_thread(lambda: guard_step(blocked, 1, "plugin controller 'b' (module m)",
                                                  limit_s=0.2)(7, None, None))
    deadline = time.monotonic() + 10
    why = None
    while why is None and time.monotonic() < deadline:
        why = stuck_call(thread.ident, grace_s=0.3)
        time.sleep(0.05)
    assert why is not None and why.startswith("plugin controller 'b' (module m): step 7 did not return within 0.2 s")
    assert "blocked outside Python" in why
    release.set()  # once it returns, the pending stop ends the step as a fault
    thread.join(10)
    assert isinstance(out.get("exc"), ControllerFault), out
    assert stuck_call(thread.ident) is None


SECOND_SET = {  # issue 20's second set: more ways a step breaks its contract (each at its step 5)
    "p_interrupt": "step 5 raised KeyboardInterrupt (no Ctrl-C came: the plugin's own)",
    "p_strings": "step 5 returned a list of dtype <U3; expected 1 real torques",
    "p_complex": "step 5 returned a ndarray of dtype complex128; expected 1 real torques",
    "p_huge": "step 5 returned shape (10000000,); expected (1,)",
    "p_generator": "step 5 returned a generator; expected 1 real torques",
    "p_writes": "step 5 raised ValueError: assignment destination is read-only",
}


def test_a_second_set_of_broken_steps_are_failed_outcomes_and_stdout_stays_clean(tmp_path):
    """A KeyboardInterrupt the plugin raises itself is not a Ctrl-C; text or complex
    numbers are not torques (numpy would have converted the one and dropped the other's
    imaginary part); a step cannot write into mbctl's sensor buffers; what a plugin
    prints goes to stderr, so --json stays JSON."""
    out = tmp_path / "run"
    names = ["std", *SECOND_SET, "p_prints"]
    proc = _mbctl("study", TWOLINK, "--set", "study.duration=0.05", "--no-record", "--json",
                  *[a for n in names for a in ("--ctrl", n)], "--out", out, cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    json.loads(proc.stdout)  # nothing but the JSON on stdout
    assert "plugin says hello on stdout" in proc.stderr
    m = json.loads((out / "summary.json").read_text())["controllers"]
    assert m["std"]["status"] == "ok" and m["p_prints"]["status"] == "ok"
    for name, why in SECOND_SET.items():
        assert m[name]["status"] == "failed" and why in m[name]["message"], (name, m[name])
        assert m[name]["message"].startswith(f"plugin controller {name!r} (entry point {name} = 'badplug:")


def test_threads_a_plugin_leaves_running_do_not_hold_mbctl_at_exit(tmp_path):
    """p_threads starts a 30 s non-daemon thread at every step from step 5: Python would
    wait for them at exit; mbctl warns once and exits."""
    t0 = time.monotonic()
    proc = _mbctl("study", TWOLINK, "--set", "study.duration=0.05", "--no-record", "-q", "--ctrl", "p_threads",
                  "--out", tmp_path / "run", cwd=tmp_path)
    assert time.monotonic() - t0 < 25, proc.stderr
    assert proc.returncode == 0, proc.stderr
    [line] = [ln for ln in proc.stderr.splitlines() if "still run" in ln]
    assert line.startswith("mbctl: warning: 45 thread(s) that plugin controllers started still run (")
    assert line.endswith("mbctl exits without waiting for them")


def test_a_ctrl_c_during_a_plugin_step_is_still_an_interrupt(tmp_path):
    """The user's Ctrl-C in a plugin's step (p_slow: 0.3 s a step) is an interrupt (exit
    130), not the plugin's failure."""
    import signal

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(PLUGINS)])}
    proc = subprocess.Popen([sys.executable, "-m", "mbctl.cli", "study", str(TWOLINK), "--set", "study.ts=0.01",
                             "--set", "study.duration=3", "--set", "sensors.speed_filter_hz=20", "--no-record",
                             "--ctrl", "p_slow", "--out", str(tmp_path / "run")], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(tmp_path.glob(".run.tmp-*")):
        time.sleep(0.05)
    time.sleep(1.0)  # well inside the run of p_slow
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err.splitlines()[-1] and "KeyboardInterrupt" not in err


def test_a_reset_that_never_returns_in_a_worker_thread_is_the_controller_s_failure():
    from mbctl.controllers import ControllerFailed
    from mbctl.simulate import limited, watched

    def stuck(*args, **kwargs):
        while True:
            time.sleep(0.01)

    def run():
        with limited(0.3):
            return watched("plugin controller 'r' (module m)", "reset", stuck)()

    thread, out = _in_a_thread(run)
    thread.join(10)
    assert isinstance(out.get("exc"), ControllerFailed), out
    assert str(out["exc"]).startswith("plugin controller 'r' (module m): reset did not return within 0.3 s")


def test_a_factory_that_never_returns_is_the_controller_s_failure():
    """In a worker thread (the watchdog) and in the main thread (the alarm): the factory
    is stopped at the limit and its failure says so (make_controller, which turns any
    exception of a factory into "its factory raised ...", does not hide it)."""
    from mbctl.controllers import CONTROLLERS, ControllerFailed, register
    from mbctl.simulate import build_controller, limited

    @register("t_factory_hangs", "a factory stuck in a Python loop")
    def factory(ctx):
        while True:
            time.sleep(0.01)

    try:
        def run():
            with limited(0.3):
                return build_controller("t_factory_hangs", None)

        thread, out = _in_a_thread(run)
        thread.join(10)
        assert isinstance(out.get("exc"), ControllerFailed), out
        assert re.match(r"plugin controller 't_factory_hangs' \(module [\w.]+\): its factory did not return within "
                        r"0\.3 s", str(out["exc"])), out
        with pytest.raises(ControllerFailed, match="its factory did not return within 0.3 s"):
            run()  # the main thread: SIGALRM
    finally:
        CONTROLLERS.table.pop("t_factory_hangs", None)
