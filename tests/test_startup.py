"""Start-up: what a process imports on the study path and for --help (issue 12).

Timing lives in benchmarks/run.py (startup.*); these tests check the imports that decide
it: heavy packages the command does not need stay out of the process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy.signal", "rerun", "dask", "distributed", "matplotlib", "pandas", "numba", "llvmlite")


def modules_after(args: list[str], cwd: Path) -> tuple[set[str], subprocess.CompletedProcess]:
    code = (
        "import atexit, sys\n"
        "atexit.register(lambda: sys.stderr.write('\\nMODULES ' + ' '.join(sorted(sys.modules)) + '\\n'))\n"
        "from mbctl.cli import main\n"
        f"sys.argv = ['mbctl', *{args!r}]\n"
        "main()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("MODULES ")]
    assert line, proc.stderr
    return set(line[-1].split()[1:]), proc


def test_study_without_recording_imports_no_heavy_package(tmp_path):
    mods, proc = modules_after(
        ["study", str(ROOT / "robots" / "twolink.urdf"), "--ctrl", "erd", "--no-record", "-q",
         "--set", "study.duration=0.05", "--out", str(tmp_path / "run")], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "pinocchio" in mods and (tmp_path / "run" / "summary.json").exists()  # it did run a study
    # (proxsuite is not a marker any more: solver = "auto" builds its solver at the first QP
    # solve, and this study takes the fast path on every step)
    assert not [m for m in mods if m.split(".")[0] in HEAVY or m.startswith("scipy.signal")]


def test_help_imports_neither_numpy_nor_the_model_stack(tmp_path):
    mods, proc = modules_after(["--help"], tmp_path)
    assert proc.returncode == 0 and "study" in proc.stdout
    assert not {"numpy", "pinocchio", "proxsuite", "scipy"} & mods


def test_import_mbctl_is_lazy_and_every_export_resolves(tmp_path):
    code = ("import sys, mbctl\n"
            "heavy = sorted(m for m in ('numpy', 'pinocchio', 'proxsuite', 'scipy', 'rerun', 'dask')"
            " if m in sys.modules)\n"
            "print('HEAVY', heavy)\n"
            "import importlib\n"
            "for name in mbctl.__all__[1:]:\n"
            "    assert getattr(mbctl, name) is getattr(importlib.import_module(mbctl._EXPORTS[name]), name)\n"
            "print('OK', 'numpy' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout  # import mbctl loads none of the heavy stack
    assert "OK True" in proc.stdout  # and every export is the defining module's object
