"""`mbctl tune`'s linear first pass on several processes (issue 19 item 2).

:func:`linear_pass_parallel` is :func:`mbctl.tune.linear_pass` (the closed-loop analysis
of every candidate, :func:`mbctl.analysis.analyze_study`) with the candidates spread over
``workers`` processes forked from this one: each child inherits the prepared model (the
robot, its linear model and the reference, which are not picklable), screens its share
and sends back only each candidate's ``linear`` dict, its unmet rules (``unmet``, a list
of :class:`mbctl.rules.Unmet`) and its ``screen`` text. The candidates are independent, so
the result is the serial pass's, candidate for candidate (tested).

A wall-time budget (``budget_s``) is one deadline shared by every process: a candidate
whose analysis would start after it is marked ``screen = "budget"``, as the serial pass
does. The chunks go out in the grid's order (coarse to fine), so what the budget cuts is
the fine end, as in the serial pass.

Where fork is not available, with one worker, or with few candidates, it runs the serial
pass. The search itself (the grid, the selection, the plant pass) stays in
:mod:`mbctl.tune`, which calls this in place of its ``linear_pass`` and hands that function
in (``serial=``): this module imports nothing of mbctl, so tune can import it at its top.
"""

from __future__ import annotations

import os
import time

MIN_PER_WORKER = 16  # fewer candidates than this per worker: the serial pass (a fork costs ~50 ms)
CHUNK = 4  # candidates per task: progress, load balance and the budget's granularity

_STATE = None  # (serial, raw, config, candidates, prepared, swing_bound, deadline, kwargs, stop flag): the children inherit it


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _screen(indices: list[int]) -> list[tuple[int, dict, list, str]]:
    serial, raw, config, candidates, prepared, swing_bound, deadline, kwargs, flag = _STATE
    mine = [candidates[i] for i in indices]
    budget = None if deadline is None else deadline - time.time()
    serial(raw, config, mine, prepared, swing_bound, None, budget_s=budget,
           stop=None if flag is None else (lambda: bool(flag.value)), **kwargs)
    return [(i, c.linear, c.unmet, c.screen) for i, c in zip(indices, mine)]


def linear_pass_parallel(raw: dict, config, candidates, prepared, swing_bound: float, progress=None,
                         workers: int | None = None, *, serial, budget_s: float | None = None, enough=None,
                         **kwargs) -> None:
    """Fill ``linear``, ``unmet`` and ``screen`` of every candidate, as ``serial`` (tune's
    ``linear_pass(raw, config, candidates, prepared, swing_bound, progress, budget_s=...,
    stop=..., enough=..., **kwargs)``) does, on ``workers`` forked processes (default: the
    cores available), within ``budget_s`` seconds of wall time in all. ``enough(cand)`` runs
    in this process on each candidate screened; once it returns True, a flag shared with
    the children stops them (the candidates not yet analysed get screen "enough")."""
    import multiprocessing as mp

    workers = default_workers() if workers is None else int(workers)
    if (workers <= 1 or len(candidates) < MIN_PER_WORKER * workers
            or "fork" not in mp.get_all_start_methods()):
        serial(raw, config, candidates, prepared, swing_bound, progress, budget_s=budget_s, enough=enough, **kwargs)
        return
    global _STATE
    ctx = mp.get_context("fork")
    flag = ctx.Value("b", 0, lock=False) if enough is not None else None
    deadline = None if budget_s is None else time.time() + budget_s
    _STATE = (serial, raw, config, candidates, prepared, swing_bound, deadline, kwargs, flag)
    chunks = [list(range(i, min(i + CHUNK, len(candidates)))) for i in range(0, len(candidates), CHUNK)]
    done = 0
    try:
        with ctx.Pool(workers) as pool:
            for results in pool.imap_unordered(_screen, chunks):
                for i, linear, unmet, screen in results:
                    candidates[i].linear = linear
                    candidates[i].unmet = unmet
                    candidates[i].screen = screen
                    if flag is not None and not flag.value and enough(candidates[i]):
                        flag.value = 1
                done += len(results)
                if progress is not None:
                    progress(done, len(candidates))
    finally:
        _STATE = None
