"""Issue 20, item 2: faults of a real Dask cluster. A `dask scheduler` and `dask worker`
processes (without nanny, so nothing restarts them) are started by each test on the
loopback interface and killed by PID in the middle of a sweep: the sweep ends with one
line and keeps every case that finished. Each test is bounded in time (its cluster and
sweep are waited for with deadlines) and kills what it started."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = ROOT / "tests" / "data" / "badplug"
pytestmark = pytest.mark.slow
TIMEOUT = 4  # the sweeps' --timeout [s]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


class Cluster:
    """A scheduler and ``n`` workers without nanny, on 127.0.0.1, in ``where``."""

    def __init__(self, where: Path, n: int = 2, extra_path: Path | None = None):
        env = _env()
        if extra_path is not None:  # plugins the workers have
            env["PYTHONPATH"] = os.pathsep.join([env["PYTHONPATH"], str(extra_path)])
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
             str(self.port), "--dashboard-address", ":0"], cwd=where, env=_env(),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.workers = [subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1", "--no-nanny",
             "--no-dashboard", "--host", "127.0.0.1"], cwd=where, env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True) for _ in range(n)]
        self._wait_for(n)

    def _wait_for(self, n: int) -> None:
        from dask.distributed import Client

        deadline = time.monotonic() + 120
        while True:
            try:
                with Client(self.address, timeout="3s") as client:
                    client.wait_for_workers(n, timeout=5)
                return
            except Exception:
                if time.monotonic() > deadline:
                    self.stop()
                    raise
                time.sleep(0.5)

    def stop(self) -> None:
        for proc in [self.scheduler, *self.workers]:
            if proc.poll() is None:
                proc.kill()
        for proc in [self.scheduler, *self.workers]:
            proc.wait(timeout=30)


@pytest.fixture
def cluster(tmp_path):
    where = tmp_path / "cluster"
    where.mkdir()
    c = Cluster(where)
    yield c
    c.stop()


def _study(tmp_path: Path) -> Path:
    study = tmp_path / "s.toml"
    study.write_text(
        f'[study]\nrobot = "{ROOT / "robots" / "twolink.urdf"}"\nduration = 0.4\ncontrollers = ["std"]\n'
        '[reference]\nmove_time = 0.5\nrest_time = 0.0\n[mpc]\nNp = 40\n')
    return study


CASES = 16
VARY = "plant.payload_scale=" + ",".join(f"{0.9 + 0.01 * i:.2f}" for i in range(CASES))


def _sweep(tmp_path: Path, address: str, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mbctl.cli", "sweep", str(_study(tmp_path)), "--vary", VARY, "--scheduler", address,
         "--timeout", str(TIMEOUT), "--out", str(out)], cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)


def _cases_done(out: Path, proc: subprocess.Popen, at_least: int = 1, timeout: float = 120) -> int:
    """Wait until the running sweep's staging directory says ``at_least`` cases are done."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        for marker in out.parent.glob(f".{out.name}.tmp-*/sweep.json"):
            try:
                done = json.loads(marker.read_text())["cases_done"]
            except (OSError, ValueError, KeyError):
                continue
            if done >= at_least:
                return done
        time.sleep(0.02)
    raise AssertionError("the sweep never got under way")


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _mbctl_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("mbctl:") and not ln.startswith("mbctl: warning:")]


def test_a_lost_worker_s_cases_are_retried_on_the_other(cluster, tmp_path):
    out = tmp_path / "o"
    proc = _sweep(tmp_path, cluster.address, out)
    _cases_done(out, proc)
    cluster.workers[0].send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    rows = _rows(out / "sweep.csv")
    assert sorted(int(r["case"]) for r in rows) == list(range(CASES))
    assert {r["status"] for r in rows} == {"ok"}
    assert json.loads((out / "sweep.json").read_text())["complete"] is True


def test_no_worker_left_fails_the_cases_left_naming_the_workers(cluster, tmp_path):
    out = tmp_path / "o"
    proc = _sweep(tmp_path, cluster.address, out)
    _cases_done(out, proc)
    for w in cluster.workers:
        w.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=180)
    assert time.monotonic() - t0 < 60  # the wait has a deadline (--timeout), not Dask's forever
    assert proc.returncode == 1 and "Traceback" not in err, err
    rows = _rows(out / "sweep.csv")
    assert sorted(int(r["case"]) for r in rows) == list(range(CASES))  # every case has its outcome
    failed = [r for r in rows if r["status"] == "failed"]
    assert failed and len(failed) < CASES
    assert all("no Dask worker left" in r["error"] and "tcp://127.0.0.1:" in r["error"] for r in failed), [r["error"] for r in failed]
    assert [r for r in rows if r["status"] == "ok"]  # the cases that finished kept their metrics


def test_a_scheduler_lost_mid_sweep_is_one_line_and_keeps_the_finished_cases(cluster, tmp_path):
    out = tmp_path / "o"
    proc = _sweep(tmp_path, cluster.address, out)
    _cases_done(out, proc)
    cluster.scheduler.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=180)
    assert time.monotonic() - t0 < 60
    assert proc.returncode == 1
    assert "Traceback" not in err and "distributed" not in err, err  # Dask's logging is quiet
    lines = _mbctl_lines(err)
    assert len(lines) == 1, err
    marker = json.loads((out / "sweep.json").read_text())
    done = marker["cases_done"]
    assert lines[0] == (f"mbctl: error: the scheduler at {cluster.address} went away; {done} of {CASES} cases "
                        f"done, kept in {out} (marked unfinished)")
    assert marker["complete"] is False and 0 < done < CASES
    rows = _rows(out / "sweep.csv")
    assert len({r["case"] for r in rows}) == done and len(rows) == done  # one controller: a row a case
    assert not list(tmp_path.glob(".o.tmp-*"))


def test_an_interrupted_sweep_keeps_its_finished_cases_beside_a_finished_sweep(cluster, tmp_path):
    """A finished sweep in the directory is never changed: the rows of the interrupted
    one go to <out>.partial."""
    out = tmp_path / "o"
    first = _sweep(tmp_path, cluster.address, out)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = _sweep(tmp_path, cluster.address, out)
    done = _cases_done(out, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    partial = tmp_path / "o.partial"
    marker = json.loads((partial / "sweep.json").read_text())
    assert marker["complete"] is False and marker["cases_done"] >= done
    assert len(_rows(partial / "sweep.csv")) == marker["cases_done"]
    assert _mbctl_lines(err)[-1] == (f"mbctl: interrupted; {out} is unchanged; {marker['cases_done']} of {CASES} "
                                     f"cases done, kept in {partial}, marked unfinished")


def test_a_stalled_handshake_times_out_at_the_timeout(tmp_path):
    """A server that sends 8 bytes of a Dask-like handshake (a plausible length) and stalls."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    stop = threading.Event()

    def stall():
        conns = []
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                continue
            conn.sendall((200).to_bytes(8, "little"))
            conns.append(conn)
        for conn in conns:
            conn.close()

    thread = threading.Thread(target=stall, daemon=True)
    thread.start()
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "mbctl.cli", "sweep", str(_study(tmp_path)), "--vary", "mpc.Np=30,40",
         "--scheduler", f"tcp://127.0.0.1:{server.getsockname()[1]}", "--timeout", str(TIMEOUT),
         "--out", str(tmp_path / "o")], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    elapsed = time.monotonic() - t0
    stop.set()
    thread.join(timeout=5)
    server.close()
    assert proc.returncode == 1
    lines = _mbctl_lines(proc.stderr)
    assert len(lines) == 1 and f"within {TIMEOUT} s" in lines[0], proc.stderr
    assert elapsed < TIMEOUT + 30  # the process start-up and the study's checks, then the timeout
    assert not (tmp_path / "o").exists()


def test_a_plugin_missing_on_a_worker_is_a_failed_row_naming_the_worker(cluster, tmp_path):
    """The sweep's process has the plugin (tests/data/badplug on its path); the workers,
    started without it, do not."""
    study = _study(tmp_path)
    env = {**_env(), "PYTHONPATH": os.pathsep.join([str(ROOT), str(PLUGINS)])}
    proc = subprocess.run(
        [sys.executable, "-m", "mbctl.cli", "sweep", str(study), "--vary", "plant.payload_scale=0.9,1.1", "--ctrl",
         "std", "--ctrl", "p_good", "--scheduler", cluster.address, "--timeout", str(TIMEOUT), "--out",
         str(tmp_path / "o")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    rows = _rows(tmp_path / "o" / "sweep.csv")
    missing = [r for r in rows if r["controller"] == "p_good"]
    assert len(missing) == 2 and all(r["status"] == "failed" for r in missing)
    assert [r["status"] for r in rows if r["controller"] == "std"] == ["ok", "ok"]  # the others run
    assert all("controller 'p_good' is not installed on the Dask worker tcp://127.0.0.1:" in r["error"]
               for r in missing)


@pytest.fixture
def plugin_cluster(tmp_path):
    """Two workers without nanny that have the broken plugins of tests/data/badplug."""
    where = tmp_path / "cluster"
    where.mkdir()
    c = Cluster(where, extra_path=PLUGINS)
    yield c
    c.stop()


def test_a_plugin_step_that_never_returns_on_a_worker_is_a_failed_row(plugin_cluster, tmp_path):
    """p_hangs loops in Python for ever (the watchdog stops it at the limit, in its worker's
    thread); p_blocks waits on a lock for ever (its thread is given up after the grace and
    its worker restarted: without a nanny, shut down). Every row comes back: std ok,
    the two plugins failed, named."""
    env = {**_env(), "PYTHONPATH": os.pathsep.join([str(ROOT), str(PLUGINS)])}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "mbctl.cli", "sweep", str(_study(tmp_path)), "--vary", "plant.payload_scale=0.9,1.1",
         "--ctrl", "std", "--ctrl", "p_hangs", "--ctrl", "p_blocks", "--ctrl", "p_good", "--scheduler",
         plugin_cluster.address, "--timeout", str(TIMEOUT), "--out", str(tmp_path / "o")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    rows = _rows(tmp_path / "o" / "sweep.csv")
    status = {(r["case"], r["controller"]): r["status"] for r in rows}
    assert status == {(c, n): ("ok" if n in ("std", "p_good") else "failed") for c in ("0", "1")
                      for n in ("std", "p_hangs", "p_blocks", "p_good")}, rows
    by = {(r["case"], r["controller"]): r["error"] for r in rows}
    for case in ("0", "1"):
        assert by[case, "p_hangs"].startswith("plugin controller 'p_hangs' (entry point p_hangs = 'badplug:hangs'): "
                                              "step 5 did not return within 10 s"), by[case, "p_hangs"]
        blocked = by[case, "p_blocks"]
        assert blocked.startswith("plugin controller 'p_blocks' (entry point p_blocks = 'badplug:blocks'): "
                                  "step 5 did not return within 10 s"), blocked
        assert "blocked outside Python" in blocked and "the Dask worker tcp://127.0.0.1:" in blocked
    assert json.loads((tmp_path / "o" / "sweep.json").read_text())["complete"] is True
    assert elapsed < 200


def test_a_frozen_worker_s_cases_are_run_by_the_other(cluster, tmp_path):
    """A worker stopped with SIGSTOP (as one whose plugin holds the interpreter in C
    code) sends no heartbeat: Dask alone would wait 5 minutes for it. mbctl removes it
    after mbctl.sweep.FROZEN_MIN_S (30 s) and its cases run on the other worker."""
    out = tmp_path / "o"
    proc = _sweep(tmp_path, cluster.address, out)
    _cases_done(out, proc)
    cluster.workers[0].send_signal(signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=240)
    finally:
        cluster.workers[0].send_signal(signal.SIGCONT)
    assert time.monotonic() - t0 < 150, err
    assert proc.returncode == 0 and "Traceback" not in err, err
    rows = _rows(out / "sweep.csv")
    assert sorted(int(r["case"]) for r in rows) == list(range(CASES))
    assert {r["status"] for r in rows} == {"ok"}


def test_a_scheduler_that_freezes_mid_sweep_is_one_line_within_the_timeout(cluster, tmp_path):
    """The second set: the scheduler stopped (SIGSTOP), not killed: its connection stays
    open and silent. The next question to it times out at --timeout: one line, the
    finished cases kept."""
    out = tmp_path / "o"
    proc = _sweep(tmp_path, cluster.address, out)
    _cases_done(out, proc)
    cluster.scheduler.send_signal(signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=180)
    finally:
        cluster.scheduler.send_signal(signal.SIGCONT)
    assert time.monotonic() - t0 < TIMEOUT + 40, err
    assert proc.returncode == 1 and "Traceback" not in err, err
    lines = _mbctl_lines(err)
    assert len(lines) == 1 and lines[0].startswith(f"mbctl: error: the scheduler at {cluster.address} went away; "), err
    marker = json.loads((out / "sweep.json").read_text())
    assert marker["complete"] is False and len(_rows(out / "sweep.csv")) == marker["cases_done"] > 0
