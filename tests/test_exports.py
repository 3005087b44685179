"""Issue 18: an attribute of the package mbctl keeps its meaning whatever was imported
before it. ``mbctl.simulate`` had been the study function until something imported the
module mbctl.simulate (a sweep, a study), which rebound it to the module."""

from __future__ import annotations

import subprocess
import sys

import pytest

ORDERS = {
    "attribute first": "a = mbctl.simulate\nimport mbctl.study, mbctl.sweep, mbctl.simulate\n",
    "import first": "import mbctl.simulate\na = mbctl.simulate\n",
    "a study first": "import mbctl.study\na = mbctl.simulate\nmbctl.run_sweep\n",
    "from-import": "from mbctl import simulate as a\nmbctl.run_study\n",
}


@pytest.mark.parametrize("order", ORDERS)
def test_mbctl_simulate_is_the_closed_loop_module_in_any_import_order(order):
    code = ("import mbctl, sys\n" + ORDERS[order]
            + "import mbctl.study\n"
              "assert a is sys.modules['mbctl.simulate'] is mbctl.simulate, (a, mbctl.simulate)\n"
              "assert callable(a.run_closed_loop) and callable(mbctl.study.simulate)\n"
              "print('OK')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "OK", proc.stderr


def test_no_export_shares_a_submodule_s_name():
    import importlib.util

    import mbctl

    clash = [n for n in mbctl._EXPORTS if importlib.util.find_spec(f"mbctl.{n}") is not None]
    assert clash == []
    with pytest.raises(AttributeError, match="no attribute 'no_such_thing'"):
        mbctl.no_such_thing  # noqa: B018
