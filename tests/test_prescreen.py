"""mbctl.prescreen: tune's linear first pass on forked processes gives the serial pass's
result, candidate for candidate."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def test_the_parallel_pre_screen_equals_the_serial_one(monkeypatch):
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform: the parallel pass falls back to the serial one")
    from mbctl import prescreen, tune
    from mbctl.study import prepare, study_for_urdf

    cfg = study_for_urdf(str(ROOT / "robots" / "twolink.urdf"))
    raw = tune.study_table(cfg)
    base = tune._config_of(raw)
    prepared = prepare(base)
    cands = tune.candidate_grid(base, prepared, set())[::60][:24]  # a spread over the grid
    serial, parallel = copy.deepcopy(cands), copy.deepcopy(cands)
    tune.linear_pass(raw, base, serial, prepared, tune.SWING_BOUND)
    monkeypatch.setattr(prescreen, "MIN_PER_WORKER", 2)
    seen = []
    prescreen.linear_pass_parallel(raw, base, parallel, prepared, tune.SWING_BOUND, workers=2,
                                   progress=lambda done, total: seen.append((done, total)), serial=tune.linear_pass)
    assert seen and seen[-1] == (len(cands), len(cands))
    assert {c.screen for c in serial} - {""}  # the subset has screened-out candidates too
    for a, b in zip(serial, parallel):
        assert a.screen == b.screen and a.unmet == b.unmet
        assert a.linear.keys() == b.linear.keys()
        assert all(_same(a.linear[k], b.linear[k]) for k in a.linear), (a.linear, b.linear)


def test_one_worker_is_the_serial_pass():
    from mbctl import prescreen

    calls = []
    prescreen.linear_pass_parallel({}, None, [object()], None, 0.1, workers=1, budget_s=7.0, analysed="nmpc",
                                   serial=lambda *a, **k: calls.append((a, k)))
    assert len(calls) == 1 and calls[0][0][2] and calls[0][0][4] == 0.1
    assert calls[0][1] == {"budget_s": 7.0, "analysed": "nmpc", "enough": None}  # the budget and the keywords reach it
