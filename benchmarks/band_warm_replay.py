#!/usr/bin/env python
"""A study's band QPs replayed warm and cold (issue 19): the bench2 loop of a study runs as
the study says, every step's QP (g, l, u) is recorded, and the same sequence is then solved
by mbctl's ProxSuite solver (mbctl.qp.ProxSuiteSolver) warm-started and from no initial
guess, twice each, alternated; DAQP at a primal tolerance of 1e-12 gives the exact optimum.

    python benchmarks/band_warm_replay.py [studies/paper_fig4.toml]

Prints mean, median and p90 iterations, solved steps, the median solve time, and how far
apart the two solutions are (and from the exact optimum).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np


def main(path: str = "studies/paper_fig4.toml") -> None:
    from mbctl.qp import MPCQP, ProxSuiteSolver
    from mbctl.study import simulate
    from mbctl.studyconfig import load_study

    seen, qps = [], []
    solve = MPCQP.solve

    def recording(self):
        if self.band is not None:
            if not qps or qps[-1] is not self:
                qps.append(self)
            seen.append((self._g.copy(), self._l.copy(), self._u.copy()))
        return solve(self)

    MPCQP.solve = recording
    try:
        simulate(load_study(path), ["bench2"])
    finally:
        MPCQP.solve = solve
    qp = qps[-1]
    H, C = np.array(qp.H), np.array(qp.C)
    print(f"{path}: {len(seen)} band QP steps, nz {H.shape[0]}, rows {C.shape[0]}, "
          f"load {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")
    res = {True: [], False: []}
    for _rep in range(2):
        for warm in (True, False):
            s = ProxSuiteSolver(H.shape[0], C.shape[0], dataclasses.replace(qp.settings, name="proxsuite",
                                                                            warm_start=warm))
            s.init(H, *seen[0][:1], C, *seen[0][1:])
            it, ok, x, t = [], [], [], []
            for g, l, u in seen:
                t0 = time.perf_counter_ns()
                ok.append(s.solve(g, l, u))
                t.append(time.perf_counter_ns() - t0)
                it.append(s.iterations)
                x.append(s.x[: qp.nU].copy())
            res[warm].append((np.array(it), np.array(ok), np.array(x), np.array(t)))
    import daqp

    sense = np.zeros(C.shape[0], np.int32)
    ex, okx = [], []
    for g, l, u in seen:
        xx, _f, flag, _ = daqp.solve(H.copy(), g.copy(), C.copy(), u.copy(), l.copy(), sense.copy(),
                                     primal_tol=1e-12)
        ex.append(xx[: qp.nU])
        okx.append(flag > 0)
    ex, okx = np.array(ex), np.array(okx)
    for warm in (True, False):
        it, ok, x, _ = res[warm][0]
        tt = np.concatenate([r[3] for r in res[warm]])
        m = ok & okx
        print(f"{'warm' if warm else 'cold'}: iterations mean {it.mean():.2f} (solved steps {it[ok].mean():.2f}), "
              f"median {np.median(it):.0f}, p90 {np.percentile(it, 90):.0f}, max {it.max()}; solved {ok.sum()}/"
              f"{ok.size}; median {np.median(tt) / 1e3:.0f} us; max |du - exact| on {m.sum()} steps "
              f"{np.abs(x[m] - ex[m]).max():.2e} N m")
    both = res[True][0][1] & res[False][0][1]
    print(f"mean iterations warm / cold {res[True][0][0].mean() / res[False][0][0].mean():.3f}; "
          f"max |du warm - du cold| where both solved {np.abs(res[True][0][2][both] - res[False][0][2][both]).max():.2e} N m")


if __name__ == "__main__":
    main(*sys.argv[1:2])
