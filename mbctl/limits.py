"""Bounded work: a study that would exhaust memory or run for days is refused up front.

Before anything large is built, mbctl estimates

- the control steps per controller, duration / ts (limit ``MAX_CONTROL_STEPS``);
- the RK4 steps of the plant over all controllers, control steps x substeps (limit
  ``MAX_RK4_STEPS``), with the automatic substeps of the arm when plant.substeps = 0;
- the memory of the dense matrices of the largest controller (prediction F and Phi, the
  reference lift N and its per-step table Z, the QP's H and constraint rows, the band
  rows of bench2) plus the time series of every controller (limit ``MAX_MEMORY_BYTES``).

A refusal is one :class:`ConfigError` that gives the estimate, the limit and what to
change. The limits are module constants: a library user with a bigger machine may raise
them (``mbctl.limits.MAX_MEMORY_BYTES = 32 * 2**30``). The time estimates in the
messages use the per-step costs measured on one laptop core (``US_PER_*``).
"""

from __future__ import annotations

import math

from mbctl.errors import ConfigError

MAX_CONTROL_STEPS = 10_000_000  # per controller: about 10 min at US_PER_CONTROL_STEP
MAX_RK4_STEPS = 100_000_000  # over all controllers: about 25 min at US_PER_RK4_STEP
MAX_MEMORY_BYTES = 4 * 2**30  # dense matrices of one controller + every time series

US_PER_CONTROL_STEP = 60.0  # controller + sensors + bookkeeping, one period [us]
US_PER_RK4_STEP = 15.0  # one RK4 step of the plant (four ABA calls) of a two-link arm [us]
# An RK4 step of an n-joint chain costs about max(1, n / RK4_JOINTS_PER_UNIT) two-link
# steps (ABA is linear in n, after a fixed per-step cost): measured side by side, 1.8x for
# 8 joints, 2.1x for 16 and 8.4x for 32 (robots/chain*.urdf). The RK4 limit counts such units.
RK4_JOINTS_PER_UNIT = 4.0


def rk4_cost(n: int) -> float:
    """An RK4 step of an ``n``-joint arm, in two-link RK4 steps [-]."""
    return max(1.0, n / RK4_JOINTS_PER_UNIT)


def _duration(seconds: float) -> str:
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.3g} s"


def _bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.3g} bytes"


def check_steps(duration: float, ts: float, substeps: int, n_controllers: int, what: str) -> float:
    """The control steps (and, with explicit substeps, the RK4 steps) are within the limits.

    what: where the duration comes from ("study.duration" or "the reference's length").
    Returns the number of control steps (a float: it may be astronomically large)."""
    n_steps = duration / ts
    if n_steps > MAX_CONTROL_STEPS:
        raise ConfigError(
            f"{what} = {duration:g} s at study.ts = {ts:g} s is {n_steps:.3g} control steps per "
            f"controller (about {_duration(n_steps * US_PER_CONTROL_STEP * 1e-6)}); the limit is "
            f"{MAX_CONTROL_STEPS:.3g} (mbctl.limits.MAX_CONTROL_STEPS): shorten the run or raise study.ts"
        )
    if substeps:
        _check_rk4(n_steps, substeps, n_controllers, f"plant.substeps = {substeps}")
    return n_steps


def _check_rk4(n_steps: float, substeps: float, n_controllers: int, what: str, n: int = 2) -> None:
    steps = float(n_steps) * float(substeps) * max(1, n_controllers)
    total = steps * rk4_cost(n)  # in two-link RK4 steps
    if total > MAX_RK4_STEPS:
        per = f" of the {n}-joint arm, {rk4_cost(n):.3g} two-link steps each," if rk4_cost(n) > 1 else ""
        raise ConfigError(
            f"{what} gives {steps:.3g} RK4 steps of the plant{per} over {n_controllers} "
            f"controller(s) of {n_steps:.3g} steps (about {_duration(total * US_PER_RK4_STEP * 1e-6)}); "
            f"the limit is {MAX_RK4_STEPS:.3g} two-link steps (mbctl.limits.MAX_RK4_STEPS)"
        )


def check_substeps(substeps: int, ts: float, n_steps: int, n_controllers: int, n: int = 2) -> None:
    """The automatic substeps of an ``n``-joint arm are within the RK4 limit (the automatic
    choice keeps |lambda_max| ts / substeps <= 0.1, so lambda_max is about 0.1 substeps / ts)."""
    _check_rk4(n_steps, substeps, n_controllers,
               f"the automatic plant.substeps = {float(substeps):.3g} (the fastest pole of the arm is "
               f"about {0.1 * float(substeps) / ts:.3g} rad/s at study.ts = {ts:g} s: is a stiffness "
               "or an inertia far off?)", n)


def _ref_bytes(n_z: int, rows: int, nU: int, Np: int, n_out: int, n_steps: int) -> float:
    """A reference model: N (rows x n_z), Z ((n_steps + 1) x n_z), the sampled plan, and
    the gains G_z, K_z (nU x n_z) with their per-step tables (n_steps x nU, twice)."""
    return rows * n_z + (n_steps + 1) * n_z + (n_steps + Np + 1) * n_out + 2 * nU * n_z + 2 * n_steps * nU


def controller_bytes(name: str, *, n: int, n_in: int, n_out: int, Np: int, Nc: int,
                     n_steps: int, band=None, horizon_every: int = 0) -> tuple[float, str]:
    """Estimated memory [bytes] of one controller's dense matrices, and the largest item."""
    n_aug = 2 * n + n_out
    rows = n_out * Np
    nU = n_in * Nc
    items = {
        "F and Phi": rows * (n_aug + nU),
        "H": 4.0 * nU * nU,  # H, its inverse, the scaled copy, ProxSuite's
        "gains": 4.0 * nU * n_aug,
    }
    n_z = {"std": n_out, "erd": 3 * n_out, "bench2": n_out}.get(name, rows)  # unknown: the worst
    items["reference"] = _ref_bytes(n_z, rows, nU, Np, n_out, n_steps)
    if name == "bench2" and band is not None:
        last = band.last_step or Np
        m = max(0, len(range(band.first_step - 1, last, band.stride))) * n_out
        n_slack = 1 if band.slack == "single" else m
        nz = nU + n_slack
        c_rows = nU + 2 * m + n_slack
        items["band QP"] = 4.0 * (nz * nz + c_rows * nz)  # H and C, ProxSuite keeps copies
        items["band rows"] = (n_steps + 1) * m + m * (n_aug + nU)
        if band.reference == "plan":
            items["band reference"] = _ref_bytes(rows, rows, 0, Np, n_out, n_steps)
    if horizon_every:
        items["horizon log"] = 2.0 * (n_steps // horizon_every + 1) * rows
    worst = max(items, key=items.get)
    return 8.0 * sum(items.values()), worst


def series_bytes(n: int, n_in: int, n_out: int, n_steps: int) -> float:
    """One run's time series: q, v, q_meas, v_est, r, y, y_meas, u_cmd, tau and the step log."""
    return n_steps * (8.0 * (4 * n + 2 * n_in + 3 * n_out) + 22.0)


def check_memory(controllers, *, n: int, n_in: int, n_out: int, Np: int, Nc: int, n_steps: int,
                 band=None, horizon_every: int = 0) -> float:
    """Refuse a study whose estimated memory exceeds MAX_MEMORY_BYTES; return the estimate."""
    per = {c: controller_bytes(c, n=n, n_in=n_in, n_out=n_out, Np=Np, Nc=Nc, n_steps=n_steps,
                               band=band, horizon_every=horizon_every) for c in controllers}
    name = max(per, key=lambda c: per[c][0])
    matrices, worst = per[name]
    total = matrices + len(per) * series_bytes(n, n_in, n_out, n_steps)
    if total > MAX_MEMORY_BYTES:
        raise ConfigError(
            f"this study needs about {_bytes(total)} of memory (controller {name!r} with mpc.Np = {Np}, "
            f"mpc.Nc = {Nc} over {n_steps} steps: {_bytes(matrices)} of dense matrices, mostly "
            f"{worst}); the limit is {_bytes(MAX_MEMORY_BYTES)} (mbctl.limits.MAX_MEMORY_BYTES): "
            "lower mpc.Np or mpc.Nc, shorten the run, or choose another controller"
        )
    return total
