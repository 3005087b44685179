"""A bare Crocoddyl Box-FDDP iteration on the nmpc problem's size (run by
benchmarks/sections/nmpc.py in a subprocess, with an interpreter whose Crocoddyl works:
the installed one, or the pinned environment that section creates): twolink, 20 intervals of 10 ms (Euler),
tip-x tracking + control cost, box |u| <= 3.2, warm-started from the shifted previous solution,
one iteration per call (as the RTI), timed by CPU time and wall time.
The differences from nmpc's problem: Crocoddyl's free forward dynamics has no joint
spring, both joints are actuated (joint_B's torque weighted 1e6 times joint_A's), and
there is no reference model, disturbance state or estimator: a lower bound of the work.
One OpenMP thread (OMP_NUM_THREADS=1): its threads spin on a loaded machine.
"""
import time, numpy as np, pinocchio as pin, crocoddyl
import sys
from pathlib import Path

model = pin.buildModelFromUrdf(str(Path(__file__).resolve().parents[1] / "robots" / "twolink.urdf"))
model.armature = np.array([2.7e-5, 0.0])
state = crocoddyl.StateMultibody(model)
act = crocoddyl.ActuationModelFull(state)
tip = model.getFrameId("tip")
N, dt = 20, 0.01
def running(ref):
    costs = crocoddyl.CostModelSum(state, act.nu)
    res = crocoddyl.ResidualModelFrameTranslation(state, tip, ref, act.nu)
    costs.addCost("tip", crocoddyl.CostModelResidual(state, crocoddyl.ActivationModelWeightedQuad(np.array([10.0, 0, 0])), res), 1.0)
    costs.addCost("u", crocoddyl.CostModelResidual(state, crocoddyl.ActivationModelWeightedQuad(np.array([1e-4, 1e2])), crocoddyl.ResidualModelControl(state, act.nu)), 1.0)
    dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, act, costs)
    m = crocoddyl.IntegratedActionModelEuler(dam, dt)
    m.u_lb = np.array([-3.2, -3.2]); m.u_ub = np.array([3.2, 3.2])
    return m
models = [running(np.array([0.0, 0.325, 0.0])) for _ in range(N)]
x0 = np.zeros(4)
prob = crocoddyl.ShootingProblem(x0, models, running(np.array([0.0, 0.325, 0.0])))
try:
    prob.nthreads = 1
except Exception as e:
    print("nthreads", e)
solver = crocoddyl.SolverBoxFDDP(prob)
solver.solve([x0] * (N + 1), [np.zeros(2)] * N, 20)
wall, cpu = [], []
xs, us = list(solver.xs), list(solver.us)
for k in range(600):
    x_ref = 0.0 + 0.02 * np.sin(2 * np.pi * k / 600)
    for i, m in enumerate(prob.runningModels):
        m.differential.costs.costs["tip"].cost.residual.reference = np.array([x_ref, 0.325, 0.0])
    prob.x0 = xs[1]
    xs = xs[1:] + [xs[-1]]; us = us[1:] + [us[-1]]
    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    solver.solve(xs, us, 1)
    c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
    wall.append((t1 - t0) / 1e3); cpu.append((c1 - c0) / 1e3)
    xs, us = list(solver.xs), list(solver.us)
cpu, wall = np.array(cpu[50:]), np.array(wall[50:])
print(f"CPU_MEDIAN_US {np.median(cpu):.3f} CPU_P99_US {np.percentile(cpu, 99):.3f}")
print(f"crocoddyl {crocoddyl.__version__ if hasattr(crocoddyl,'__version__') else ''} pin {pin.__version__}: Box-FDDP 1 iteration, N={N}: CPU median {np.median(cpu):.1f} us p99 {np.percentile(cpu,99):.1f}; wall median {np.median(wall):.1f} p99 {np.percentile(wall,99):.1f}")
