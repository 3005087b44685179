"""Small real sweeps: on the embedded local cluster, and on a `dask scheduler` and
`dask worker` started in another directory (one pair shared by the tests of this module)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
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


@pytest.mark.slow
def test_sweep_reports_every_case_and_survives_a_failing_one(dask_cluster):
    # payload_delta = -0.24 kg leaves the plant almost without payload: it diverges.
    raw = {**RAW, "study": {**RAW["study"], "duration": 0.4}}
    plan = plan_sweep(raw, [parse_vary("plant.payload_delta=-0.24,0.0,0.02")])
    result = run_sweep(raw, "", plan, ["std", "erd"], scheduler=dask_cluster)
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


@pytest.mark.slow
def test_sweep_cli_writes_csv_and_figure(tmp_path):
    """On the embedded local cluster that `mbctl sweep --workers` starts itself."""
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
    # each case's wall time and its worker's peak memory (a process with pinocchio, numpy
    # and Dask loaded is over 50 MB), summed up per worker in sweep.json and the printout
    assert all(float(r["case_wall_s"]) > 0 for r in rows)
    assert all(r["worker"].startswith("tcp://") and float(r["worker_peak_rss_mb"]) > 50 for r in rows)
    meta = json.loads((tmp_path / "o" / "sweep.json").read_text())
    peaks = {r["worker"]: float(r["worker_peak_rss_mb"]) for r in rows}
    assert set(meta["worker_peak_rss_mb"]) == set(peaks) and meta["case_wall_s_mean"] > 0
    assert "peak memory per worker: " in res.output and " MB" in res.output


def test_peak_memory_is_this_process_own_high_water_mark():
    """VmHWM, not ru_maxrss: 80 MB allocated and touched here raise it by about 80 MB."""
    code = ("import numpy as np\nfrom mbctl.sweep import peak_rss_mb\nbefore = peak_rss_mb()\n"
            "block = np.ones(10_000_000)\nprint(before, peak_rss_mb(), block.sum())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    before, after = float(out[0]), float(out[1])
    assert 20 < before < after and after - before > 60, (before, after)


@pytest.mark.slow
def test_sweep_over_a_text_key_plots_categories(tmp_path, dask_cluster):
    from mbctl.sweep import plot_sweep

    plan = plan_sweep(RAW, [parse_vary("mpc.output=kinematic,linear")])
    result = run_sweep(RAW, "", plan, ["erd"], scheduler=dask_cluster)
    assert [r["mpc.output"] for r in result.rows] == ["kinematic", "linear"]
    assert plot_sweep(result, tmp_path / "s.png").stat().st_size > 10_000




def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def external_scheduler(tmp_path_factory):
    """`dask scheduler` and one `dask worker`, started from an empty directory elsewhere,
    with this checkout on PYTHONPATH (the worker imports mbctl, nothing else of ours)."""
    where = tmp_path_factory.mktemp("elsewhere")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", ":0"],
                              cwd=where, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                                   "--nthreads", "1", "--no-dashboard"], cwd=where, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
    from dask.distributed import Client

    deadline = time.monotonic() + 90
    while True:
        try:
            with Client(address, timeout="2s") as client:
                client.wait_for_workers(1, timeout=5)
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    yield address, where
    for proc in procs:
        os.killpg(proc.pid, signal.SIGTERM)
    for proc in procs:
        proc.wait(timeout=30)


def _project(tmp_path: Path) -> Path:
    """A project with a study that names its robot relatively (as studies/*.toml do)."""
    proj = tmp_path / "proj"
    (proj / "studies").mkdir(parents=True)
    shutil.copytree(ROOT / "robots", proj / "robots")
    study = proj / "studies" / "s.toml"
    study.write_text('[study]\nrobot = "../robots/twolink.urdf"\nduration = 0.15\ncontrollers = ["std", "erd"]\n'
                     '[reference]\nmove_time = 0.5\nrest_time = 0.0\n[mpc]\nNp = 40\n'
                     '[bench2]\nfirst_step = 1\nlast_step = 40\n')
    return study


@pytest.mark.slow
def test_sweep_on_a_worker_that_shares_no_files(external_scheduler, tmp_path):
    """The worker runs in another directory and the robot files are gone before any task
    runs: each task carries its study and the URDF and sidecar text."""
    from mbctl._util import tomllib
    from mbctl.sweep import case_configs

    address, where = external_scheduler
    study = _project(tmp_path)
    raw = tomllib.loads(study.read_text())
    plan = plan_sweep({**raw, "study": {**raw["study"], "robot": str(study.parent / raw["study"]["robot"])}},
                      [parse_vary("plant.payload_scale=0.9,1.1")])
    configs = case_configs(raw, str(study), plan)
    shutil.rmtree(study.parent.parent / "robots")
    result = run_sweep(raw, str(study), plan, ["std", "erd"], scheduler=address, configs=configs)
    assert result.workers == 1
    assert [(r["case"], r["controller"], r["status"]) for r in result.rows] == [
        (0, "std", "ok"), (0, "erd", "ok"), (1, "std", "ok"), (1, "erd", "ok")]
    assert result.rows[0]["e_rms_mm"] != result.rows[2]["e_rms_mm"]  # the payload did change
    assert not any(where.iterdir())  # the worker wrote nothing where it runs


@pytest.mark.slow
def test_a_failing_controller_keeps_the_others_and_the_sweep_exits_1(external_scheduler, tmp_path):
    """bench2's band outside the horizon in case 1 fails bench2 alone: std keeps its metrics,
    equal to its metrics in case 0 (bench2 settings do not touch std). CSV and figure are
    written, the JSON is strict, and the exit status is 1."""
    address, _ = external_scheduler
    study = _project(tmp_path)
    out = tmp_path / "o"
    res = CliRunner().invoke(app, ["sweep", str(study), "--vary", "bench2.first_step=1,60", "-c", "std", "-c", "bench2",
                                   "--scheduler", address, "--out", str(out), "--json"])
    assert res.exit_code == 1, res.output
    def no_constants(name):
        raise AssertionError(f"{name} is not JSON")

    rows = json.loads(res.stdout, parse_constant=no_constants)
    by = {(r["case"], r["controller"]): r for r in rows}
    assert by[1, "bench2"]["status"] == "failed" and "bench2 band steps 60..40" in by[1, "bench2"]["error"]
    assert by[1, "std"]["status"] == "ok" and by[0, "std"]["status"] == "ok"
    assert by[1, "std"]["e_rms_mm"] == by[0, "std"]["e_rms_mm"] and by[1, "std"]["e_rms_mm"] > 0
    assert by[1, "bench2"]["e_rms_mm"] is None
    assert "did not end ok" in res.stderr and "Traceback" not in res.stderr
    assert (out / "sweep.csv").is_file() and (out / "sweep.png").is_file()
    csv_rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [r["status"] for r in csv_rows if r["controller"] == "std"] == ["ok", "ok"]


def test_c_output_on_stdout_goes_to_stderr_during_a_case(tmp_path):
    """LAPACK reports bad input by printing on the C stdout; in a case it goes to stderr."""
    code = (
        "import numpy as np\n"
        "from mbctl.sweep import _c_stdout_to_stderr\n"
        "with _c_stdout_to_stderr():\n"
        "    try:\n"
        "        np.linalg.lstsq(np.full((3, 3), np.nan), np.ones(3), rcond=None)\n"
        "    except np.linalg.LinAlgError:\n"
        "        pass\n"
        "print('clean')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout == "clean\n"
    assert "On entry to DLASCL" in proc.stderr  # it was printed, just not on stdout


@pytest.mark.parametrize("address, message", [
    ("http://127.0.0.1:8786", "unknown scheme 'http'"),
    ("tcp://127.0.0.1", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:{closed}", "cannot reach a Dask scheduler"),
    ("tcp://127.0.0.1:{http}", "no Dask scheduler answered"),
    ("tcp://127.0.0.1:{chatty}", "not a Dask scheduler"),
])
def test_bad_scheduler_address_is_one_line_within_seconds(address, message, tmp_path):
    import threading

    http = socket.socket()  # accepts and waits for a request, as an HTTP server does
    http.bind(("127.0.0.1", 0))
    http.listen()
    chatty = socket.socket()  # speaks first, but not Dask (a proxy's banner)
    chatty.bind(("127.0.0.1", 0))
    chatty.listen()

    def banner():
        with contextlib.suppress(OSError):
            conn, _ = chatty.accept()
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")
            conn.close()

    import contextlib

    threading.Thread(target=banner, daemon=True).start()
    address = address.format(closed=_free_port(), http=http.getsockname()[1], chatty=chatty.getsockname()[1])
    study = _project(tmp_path)
    t0 = time.monotonic()
    res = CliRunner().invoke(app, ["sweep", str(study), "--vary", "mpc.Np=30", "--scheduler", address,
                                   "--out", str(tmp_path / "o"), "--timeout", "2"])
    elapsed = time.monotonic() - t0
    http.close()
    chatty.close()
    assert res.exit_code == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("mbctl:") and not ln.startswith("mbctl: warning:")]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.stderr, res.stderr
    assert elapsed < 30  # "within seconds"; a generous bound for a loaded machine, not a benchmark


def test_workers_zero_is_an_mbctl_error(tmp_path):
    res = CliRunner().invoke(app, ["sweep", str(_project(tmp_path)), "--vary", "mpc.Np=30", "--workers", "0"])
    assert res.exit_code == 1 and res.stderr.startswith("mbctl: error: --workers 0; expected >= 1")


@pytest.mark.slow
def test_ctrl_c_while_the_local_cluster_starts_is_one_line_and_130(tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C: one line, no traceback,
    no Dask process left behind."""
    study = _project(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "mbctl.cli", "sweep", str(study), "--vary",
                             "plant.payload_scale=0.9,1.0,1.1", "--workers", "1", "--out", str(tmp_path / "o")],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, start_new_session=True,
                            # a background shell may have ignored SIGINT, and Python keeps it ignored
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # Interrupt as soon as this mbctl's own cluster helper exists: it then imports Dask
    # (about 0.5 s) before it starts a scheduler, so the interrupt lands while the
    # cluster starts.
    t0, helper = time.monotonic(), ""
    while not helper:
        assert proc.poll() is None and time.monotonic() - t0 < 60, "the local cluster never started"
        time.sleep(0.01)
        helper = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "mbctl._localcluster 1"],
                                capture_output=True, text=True).stdout.split()
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == f"mbctl: interrupted; {tmp_path / 'o'} is unfinished; nothing in it was changed"
    assert "Traceback" not in err and out == ""
    time.sleep(1)
    # the helper and every worker it started are gone (its session is killed; a zombie
    # waiting for the init process to reap it runs nothing)
    assert not Path(f"/proc/{helper[0]}").exists()
    left = subprocess.run(["pgrep", "-a", "-s", helper[0], "-r", "R,S,D,T"], capture_output=True, text=True).stdout
    assert left == "", (helper, left)


@given(st.integers(0, 2000), st.integers(1, 64))
@settings(max_examples=200, deadline=None)
def test_batches_cover_every_case_once_and_shrink_to_single_cases(n_cases, n_workers):
    """Guided self-scheduling: sizes add up to the cases, never grow, stay within
    BATCH_MAX, and the last n_workers tasks hold one case each when there are enough
    cases (so no worker is left with a whole batch after the others finish)."""
    from mbctl.sweep import BATCH_MAX, batch_sizes

    sizes = batch_sizes(n_cases, n_workers)
    assert sum(sizes) == n_cases and all(1 <= s <= BATCH_MAX for s in sizes)
    assert all(a >= b for a, b in zip(sizes, sizes[1:]))
    if n_cases >= 2 * n_workers:
        assert sizes[-n_workers:] == [1] * n_workers
    if n_cases >= 2 * n_workers * BATCH_MAX:
        assert sizes[0] == BATCH_MAX  # few tasks while many cases are left


def test_the_sweep_figure_labels_a_cart_s_force_in_newtons(tmp_path, monkeypatch):
    """plot_sweep labels the torque metrics in the inputs' unit (N for a prismatic joint)."""
    from matplotlib.figure import Figure

    from mbctl.sweep import SweepResult, plot_sweep

    rows = [{"case": i, "plant.payload_scale": v, "controller": "std", "status": "ok", "e_max_mm": 1.0 + i,
             "e_rms_mm": 0.5, "tau_rms_nm": 0.1} for i, v in enumerate((0.9, 1.1))]
    result = SweepResult(rows, ["plant.payload_scale"], ["std"], 1.0, 1, ["plant.payload_scale"])
    labels = {}
    real = Figure.savefig

    def keep(fig, path, *args, **kwargs):
        labels["y"] = [ax.get_ylabel() for ax in fig.axes]
        return real(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    plot_sweep(result, tmp_path / "s.png", effort="N")
    assert labels["y"] == ["e_max [mm]", "e_rms [mm]", "tau_rms [N]"]
    plot_sweep(result, tmp_path / "s.png")
    assert labels["y"][-1] == "tau_rms [N m]"
