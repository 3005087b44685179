"""The embedded Dask cluster of ``mbctl sweep``, hosted by a helper process in its own
session (``python -m mbctl._localcluster N``).

In its own session, the scheduler and the worker processes never see the terminal's
Ctrl-C: only the mbctl process does, and it stops them (no Dask tracebacks, also while
the cluster is starting). The workers' stdout and stderr go to a log file, so what C
libraries print there (LAPACK's "On entry to DLASCL ...") never reaches mbctl's stdout.
The helper prints the scheduler address on its own stdout and runs until that stdin
closes (mbctl exits, or is killed).
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mbctl.errors import MbctlError

START_TIMEOUT_S = 120.0


@contextlib.contextmanager
def local_cluster(workers: int):
    """The address of a local cluster of ``workers`` single-threaded worker processes."""
    log = tempfile.TemporaryFile(prefix="mbctl-dask-")
    env = dict(os.environ)
    # the workers import this mbctl, wherever it comes from (a checkout, a wheel)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mbctl._localcluster", str(workers)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True,
    )
    try:
        address = _read_address(proc, log)
        yield address
    finally:
        _stop(proc)
        log.close()


def _read_address(proc, log) -> str:
    deadline = time.monotonic() + START_TIMEOUT_S
    line = b""
    while not line.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            raise MbctlError(f"the local Dask cluster did not start within {START_TIMEOUT_S:g} s")
        ready, _, _ = select.select([proc.stdout], [], [], min(left, 0.2))
        if ready:
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                log.seek(0)
                tail = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
                raise MbctlError("the local Dask cluster failed to start"
                                 + (f" ({tail[-1].strip()})" if tail else ""))
            line += chunk
    return line.decode().strip()


def _stop(proc) -> None:
    """Close the helper's stdin (it closes the cluster); kill its session if it lingers."""
    with contextlib.suppress(OSError):
        proc.stdin.close()
    try:
        proc.wait(timeout=10)
    except (subprocess.TimeoutExpired, KeyboardInterrupt):
        pass
    with contextlib.suppress(OSError):
        os.killpg(proc.pid, signal.SIGKILL)  # the helper and every worker process it started
    with contextlib.suppress(Exception):
        proc.wait(timeout=5)
    with contextlib.suppress(OSError):
        proc.stdout.close()


def _serve(workers: int) -> None:
    import warnings

    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # the workers inherit fd 1: their stdout goes to the log, not to mbctl
    warnings.filterwarnings("ignore")
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=50) as cluster:
        out.write(cluster.scheduler_address + "\n")
        out.close()
        sys.stdin.buffer.read()  # until mbctl closes it, or goes away


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
