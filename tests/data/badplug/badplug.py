"""Plugin controllers that break the contract in every way (tests/test_plugin_sandbox.py):
found through badplug-0.1.dist-info/entry_points.txt when this folder is on sys.path."""

import sys, threading, time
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
            if m == "hangs":  # a Python loop that never ends (its own except Exception swallows nothing of mbctl's)
                while True:
                    try:
                        time.sleep(0.01)
                    except Exception:
                        pass
            if m == "blocks":  # blocked outside Python for ever (a lock, a C call)
                threading.Event().wait()
            if m == "swallows":  # catches everything, even the stop, and loops on
                while True:
                    try:
                        time.sleep(0.01)
                    except BaseException:
                        pass
            if m == "interrupt": raise KeyboardInterrupt
            if m == "huge": return np.zeros(10**7)
            if m == "generator": return (x for x in self.u)
            if m == "strings": return ["1.0"] * self.n_in
            if m == "complex": return self.u + 1j
            if m == "prints":
                print("plugin says hello on stdout", k)
            if m == "writes": q_meas[0] = 0.0  # into mbctl's sensor buffer
            if m == "threads":
                threading.Thread(target=time.sleep, args=(30,), daemon=False).start()
        if m == "slow": time.sleep(0.3)
        return self.u

def raises(ctx): return Ctrl(ctx, "raises")
def shape(ctx): return Ctrl(ctx, "shape")
def none(ctx): return Ctrl(ctx, "none")
def nan(ctx): return Ctrl(ctx, "nan")
def exits(ctx): return Ctrl(ctx, "exits")
def slow(ctx): return Ctrl(ctx, "slow")
def good(ctx): return Ctrl(ctx, "good")
def hangs(ctx): return Ctrl(ctx, "hangs")
def blocks(ctx): return Ctrl(ctx, "blocks")
def swallows(ctx): return Ctrl(ctx, "swallows")
def interrupt(ctx): return Ctrl(ctx, "interrupt")
def huge(ctx): return Ctrl(ctx, "huge")
def generator(ctx): return Ctrl(ctx, "generator")
def strings(ctx): return Ctrl(ctx, "strings")
def complex_(ctx): return Ctrl(ctx, "complex")
def prints(ctx): return Ctrl(ctx, "prints")
def threads(ctx): return Ctrl(ctx, "threads")
def writes(ctx): return Ctrl(ctx, "writes")
def factory_raises(ctx): raise RuntimeError("no factory today")
NOT_CALLABLE = 42
