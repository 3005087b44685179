#!/usr/bin/env python
"""The log-log plot of docs/performance.md: a closed-loop step's cost and the loop's speed
against the chain length, from a benchmark report.

    python benchmarks/run.py --only scaling --json > scaling.json
    python benchmarks/plot_scaling.py scaling.json docs/scaling.png

Step cost: sensors + erd step + plant period (the default integrator), medians, per n
(details.scaling.links). Speed: simulated seconds per wall second of that loop (Ts / step
cost), and the whole-study figure of the 32-link chain (scaling.study_realtime_n32: std
and erd in one process, start-up and derived defaults' design included).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    report = json.loads(Path(argv[0]).read_text())
    rows = report["details"]["scaling"]["links"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    n = np.array([r["links"] for r in rows], float)
    step = np.array([r["step_us"] for r in rows])
    parts = {"controller (erd)": [r["ctrl"]["median_us"] for r in rows],
             "plant (default integrator)": [r["plant"]["median_us"] for r in rows],
             "sensors": [r["sensors"]["median_us"] for r in rows]}
    a = report["figures"]["scaling.step_exponent"]["value"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.loglog(n, step, "o-", color="k", label=f"closed-loop step (~ n^{a:.2f})")
    for label, v in parts.items():
        ax1.loglog(n, v, ".--", label=label)
    for r in rows:
        ax1.annotate(f"{r['integrator']} x{r['substeps']}", (r["links"], r["plant"]["median_us"]),
                     textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax1.set_xlabel("links n")
    ax1.set_ylabel("median cost per 1 ms period [us]")
    ax1.set_xticks(n, [str(int(x)) for x in n])
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.loglog(n, 1000.0 / step, "o-", color="k", label="closed loop: Ts / step cost")
    s = report["figures"].get("scaling.study_realtime_n32")
    big = report["details"]["scaling"].get("n32") or {}
    if s is not None and big:
        ax2.loglog([big["links"]], [s["value"]], "s", color="C3", label="whole mbctl study process (std + erd)")
    ax2.axhline(1.0, color="grey", lw=0.8)
    ax2.set_xlabel("links n")
    ax2.set_ylabel("simulated s / wall s")
    ax2.set_xticks(n, [str(int(x)) for x in n])
    ax2.legend(fontsize=8)
    ax2.grid(True, which="both", alpha=0.3)
    m = report["machine"]
    fig.suptitle(f"generated chains (benchmarks/chains.py), mbctl at {m.get('git', '?')}, load "
                 f"{m['loadavg_start']} -> {m['loadavg_end']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(argv[1], dpi=110)
    print(f"wrote {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
