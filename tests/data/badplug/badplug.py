"""Plugin controllers that break the contract in every way (tests/test_plugin_sandbox.py):
found through badplug-0.1.dist-info/entry_points.txt when this folder is on sys.path."""

import sys, time
import numpy as np
from mbctl.mpc import StepLog

class Ctrl:
    def __init__(self, ctx, mode):
        self.n_in = ctx.lm.n_in
        self.mode = mode
        self.log = StepLog.empty(0)
        self.u = np.zeros(self.n_in)
    def reset(self, q_meas, v_est, u_prev=None, n_steps=0, horizon_every=0):
        self.log = StepLog.empty(n_steps)
        if u_prev is not None:
            self.u[:] = u_prev
    def step(self, k, q_meas, v_est):
        m = self.mode
        if k >= 5:
            if m == "raises": raise ValueError("boom")
            if m == "shape": return np.zeros(self.n_in + 1)
            if m == "none": return None
            if m == "nan": return np.full(self.n_in, np.nan)
            if m == "exits": sys.exit(4)
        if m == "slow": time.sleep(0.3)
        return self.u

def raises(ctx): return Ctrl(ctx, "raises")
def shape(ctx): return Ctrl(ctx, "shape")
def none(ctx): return Ctrl(ctx, "none")
def nan(ctx): return Ctrl(ctx, "nan")
def exits(ctx): return Ctrl(ctx, "exits")
def slow(ctx): return Ctrl(ctx, "slow")
def good(ctx): return Ctrl(ctx, "good")
def factory_raises(ctx): raise RuntimeError("no factory today")
NOT_CALLABLE = 42
