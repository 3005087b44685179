"""A penalty on the tip's predicted speed over the horizon, as an mbctl cost term.

In the velocity form x = [dx_d; y] (mbctl eq. 4-5) the tip's increment over one period is
y(k+i) - y(k+i-1) = Cd dx_d(k+i), the linear model's output rows applied to the predicted
state increments. So its speed is a linear map of the predicted state,

    v(k+i) = E x(k+i),   E = [Cd, 0] / Ts,   J_v = sum_i w |v(k+i)|^2,

and the term's rows are mbctl's prediction rows of E (:meth:`mbctl.costs.Horizon.rows`):
v = F_v x(k) + Phi_v dU. A speed the reference asks for costs too: this is a damping term
on the tip, not a tracking term. Registered as the cost term "tip_speed", with its own study
section [tip_speed].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl import schema
from mbctl.costs import CostTerm, quadratic, register_cost

__all__ = ["TipSpeed", "TipSpeedConfig"]


@dataclass(frozen=True)
@schema.bounded("tip_speed", weight=schema.at_least(0.0))
class TipSpeedConfig:
    """The [tip_speed] section of a study.

    weight: weight on the tip's predicted speed over the horizon [1/(m/s)^2]; 0 (the
        default) leaves the cost as it is.
    """

    weight: float = 0.0



@register_cost("tip_speed", config=TipSpeedConfig, summary="a penalty on the tip's predicted speed (plugin)")
class TipSpeed(CostTerm):
    """w |(y(k+i) - y(k+i-1)) / Ts|^2 over the horizon i = 1 .. Np."""

    key = "tip_speed"

    def __init__(self, weight: float):
        self.weight = float(weight)

    @classmethod
    def from_config(cls, cfg: TipSpeedConfig):
        return cls(cfg.weight) if cfg.weight > 0 else None

    def block(self, h):
        vf = h.vf
        n_out = vf.C.shape[0]
        E = np.hstack([vf.Cd, np.zeros((n_out, n_out))]) / vf.ts  # v(k+i) = E x(k+i)
        F_v, Phi_v = h.rows(E)
        return quadratic(F_v, Phi_v, np.full(n_out * h.Np, self.weight))
