"""The compiled paths of the closed loop, in one place: the sensors, the plant, the QP's
vectors and the MPC controller's step with their arithmetic in numba kernels
(:mod:`mbctl.kernels`), for ``study.kernels = "numba"`` (:func:`mbctl.simulate.run_steps_compiled`).

Each function takes a built object and returns a closure with the signature the compiled
loop calls; it gives the same numbers as the object's own numpy method to round-off. The
objects lay out their per-step vectors in one buffer each (:mod:`mbctl.kernels_layout`), so
that a kernel takes one argument; the numpy paths use the same buffers.

- :func:`sensors_measure`: :meth:`mbctl.plant.Sensors.measure`, and row k of the recordings.
- :func:`plant_advance`: :meth:`mbctl.plant.Plant.step` (the ``pin.aba`` calls stay
  Pinocchio's), and row k of the command and applied torque.
- :func:`qp_update`, :func:`qp_accept`: :meth:`mbctl.qp.MPCQP.update`, and the copy of a
  solution into the controller's buffer with its slack and band test.
- :func:`controller_step`: :meth:`mbctl.mpc.MPCController.step` (the state, the optimum, its
  box test; the output's kinematics stay Pinocchio's and a step that leaves the box solves
  the QP); any other controller's own ``step``.

numba is imported by the first call (about 0.5 s with the cached kernels), never by
``import mbctl.compiled``.
"""

from __future__ import annotations

import numpy as np

from mbctl.mpc import FALLBACK, FAST_PATH, QP_SOLVED, MPCController
from mbctl.plant import Plant, Sensors
from mbctl.qp import MPCQP


def sensors_measure(sen: Sensors):
    """``measure(q, s, X, M, k)``: the sensors' sample of q in one compiled call, which also
    writes X[k] = s (the true [q; v]) and M[k] = [q_meas; v_est]."""
    from mbctl.kernels import sensors_measure as kernel  # lazy: numba, ~0.5 s to import with the cached kernels

    B, noise, rng, noisy, draw = sen._B, sen.config.angle_noise, sen.rng, sen._noisy, sen._draw
    if sen._scalar and not sen.filter.passthrough:  # the scalar path keeps its own state
        sen._q_prev[:] = sen._qp_list
        sen.filter.z[0] = sen._z_list

    if noise > 0:
        def measure(q, s, X, M, k):
            rng.standard_normal(out=draw)  # as measure() does
            np.multiply(draw, noise, out=draw)
            np.add(q, draw, out=noisy)
            kernel(noisy, B, s, X, M, k)
    else:
        def measure(q, s, X, M, k):
            kernel(q, B, s, X, M, k)

    return measure


def plant_advance(sim: Plant):
    """``advance(u_cmd, U, T, k)``: one control period of the plant with the arithmetic
    between the Pinocchio calls compiled; writes U[k] = u_cmd and T[k] = the applied torque.
    The same integrator (RK4, or Rosenbrock), actuator lag and divergence test as
    :meth:`mbctl.plant.Plant.step`, to round-off."""
    if not sim.has_kernels:
        raise NotImplementedError(f"the {type(sim).__name__} has no compiled kernels; run it with "
                                  "study.kernels = 'python'")
    if sim.integrator == "rosenbrock":
        return _plant_rosenbrock(sim)
    from mbctl.kernels import (  # lazy: numba, ~0.5 s to import with the cached kernels
        plant_begin, plant_final, plant_final_more, plant_stage0, plant_stage1, plant_stage2)

    sim._layout.fill_constants(sim._B, sim.config.actuator_tau != 0, *sim._decay, sim.h, sim._KD,
                               sim._s_lo_list, sim._s_hi_list, sim._rk4_weights, sim._limit_list,
                               sim._c_act, sim._act_list)
    aba, model, data, B, f = sim._aba, sim.model, sim.data, sim._B, sim._f
    (_, q0, v0, _, _), (_, q1, v1, _, _), (_, q2, v2, _, _), (_, q3, v3, _, _) = sim._stages
    substeps, check = sim.substeps, sim._check
    # every substep but the last ends by preparing the next one's force
    finals = [plant_final_more] * (substeps - 1) + [plant_final]

    def advance(u_cmd, U, T, k):
        plant_begin(B, u_cmd, U, T, k)
        for final in finals:
            plant_stage0(B, aba(model, data, q0, v0, f))
            plant_stage1(B, aba(model, data, q1, v1, f))
            plant_stage2(B, aba(model, data, q2, v2, f))
            ok = final(B, aba(model, data, q3, v3, f))
        if not ok:
            check()  # raises the SimulationError that names the joint

    return advance


def _plant_rosenbrock(sim: Plant):
    """The Rosenbrock step with its arithmetic in compiled calls (:mod:`mbctl.kernels`)
    between pin.computeABADerivatives and the two pin.aba calls of each substep; the same
    numbers as :meth:`mbctl.integrators.Rosenbrock.step` to round-off (LU factors instead of
    the inverse)."""
    from mbctl.kernels import (  # lazy: numba, ~0.5 s to import with the cached kernels
        plant_ros_begin, plant_ros_final, plant_ros_stage1, plant_ros_stage2)

    ros = sim.scheme  # mbctl.integrators.Rosenbrock: its buffer holds the plant's state
    W, Mx, piv = ros._RW, ros._Mx, ros._piv
    abad, aba, model, data = ros._abad, ros._aba, ros.model, ros.data
    q, v, f = ros.q, ros.v, ros._fr
    yq, yv = ros._y[: ros.n], ros._y[ros.n :]
    ddq, dq, dv, Minv = ros._ddq, ros._dq, ros._dv, ros._Minv
    subs, check = range(ros.substeps), sim._check

    def advance(u_cmd, U, T, k):
        plant_ros_begin(W, u_cmd, U, T, k)
        for j in subs:
            abad(model, data, q, v, f)
            plant_ros_stage1(W, Mx, piv, j, ddq, dq, dv, Minv)
            plant_ros_stage2(W, Mx, piv, j, aba(model, data, yq, yv, f))
            ok = plant_ros_final(W, Mx, piv, j, aba(model, data, yq, yv, f))
        if not ok:
            check()

    return advance


def qp_band_rows(qp: MPCQP):
    """(F_s, NZ_s) of the QP's band rows for the kernels: empty without a band."""
    if qp.band is not None:
        return qp._F_s, qp._NZ_s
    return np.zeros((0, qp._G_x_s.shape[1])), np.zeros((1, 0))


def qp_update(qp: MPCQP):
    """``update(k, x, u_prev)``: :meth:`mbctl.qp.MPCQP.update` as one compiled call; the QP's
    own method for a model schedule (which reloads the solver's H)."""
    if qp._every:
        return qp.update
    from mbctl.kernels import qp_update as kernel  # lazy: numba, ~0.5 s to import with the cached kernels

    G_x_s, GzZ_s, P = qp._G_x_s, qp._GzZ_s, qp._P
    F_s, NZ_s = qp_band_rows(qp)

    def update(k, x, u_prev):
        kernel(G_x_s, F_s, GzZ_s, NZ_s, k, x, u_prev, P)

    return update


BAND_TOL = 1e-9 + 1e-6  # a band row binds within this many band units (MPCQP.band_active)


def _band_matrix(qp: MPCQP) -> np.ndarray:
    """The QP's band rows of C for the kernels: none without a band."""
    return qp._C_band if qp.band is not None else np.zeros((0, qp.nz))


def qp_accept(qp: MPCQP, B: np.ndarray, tol: float = BAND_TOL):
    """For a controller whose buffer is B (:class:`mbctl.kernels_layout.MPCLayout`): after a
    successful solve, ``accept(z)`` writes dU and u(k) into B and returns (the largest
    slack, whether a band row binds within ``tol``), in one compiled call."""
    from mbctl.kernels import mpc_qp_accept  # lazy: numba, ~0.5 s to import with the cached kernels

    C_band, P = _band_matrix(qp), qp._P

    def accept(z):
        return mpc_qp_accept(z, B, C_band, P, tol)

    return accept


def _solve_qp(ctrl: MPCController, updated: bool = False):
    """The controller's QP step and u(k) = u(k-1) + dU_0, with the QP's update, the copy of
    its solution, the slack and the band test compiled; ``updated``: the step has written
    the QP's vectors already (mbctl.kernels.mpc_qp_prepare)."""
    from mbctl.kernels import mpc_qp_accept  # lazy: numba, ~0.5 s to import with the cached kernels

    qp, clip, u, dU_first = ctrl.qp, ctrl._clip_to_box, ctrl.u, ctrl._dU_first
    update, x, u_prev, B = qp_update(qp), ctrl.x, ctrl.u_prev, ctrl._B
    C_band, P, tol = _band_matrix(qp), qp._P, BAND_TOL  # (qp_accept's call, without its closure)

    def solve_qp(k):
        if not updated:
            update(k, x, u_prev)
        if not qp.solve():
            clip()  # the fallback: the unconstrained optimum (already in dU), clipped to the box
            np.add(u_prev, dU_first, out=u)
            u_prev[:] = u
            return FALLBACK, qp.iterations, 0.0, False
        slack, active = mpc_qp_accept(qp.solver.x, B, C_band, P, tol)
        return QP_SOLVED, qp.iterations, slack, active

    return solve_qp


def controller_step(ctrl):
    """``step(k, q_meas, v_est) -> u(k)`` of the compiled loop: an MPC controller's step with
    its arithmetic compiled (after ``ctrl.reset``: it binds the run's log); its numpy
    ``step`` where the kernels do not apply (a model-based estimator, an angle term's
    offset); any other controller's own ``step``."""
    if not isinstance(ctrl, MPCController) or ctrl.estimator is not None or ctrl._offset:
        return ctrl.step
    from mbctl.kernels import mpc_fast, mpc_optimum, mpc_state  # lazy: numba, ~0.5 s to import with the cached kernels

    B, u, KzZ = ctrl._B, ctrl.u, ctrl._KzZ
    measure_output, perf = ctrl.state.output_writer(), ctrl._perf
    always_qp = ctrl._always_qp
    qp = ctrl.qp
    prepare = None
    if always_qp and not ctrl._every and not qp._every:
        from mbctl.kernels import mpc_qp_prepare as prepare  # lazy: numba, ~0.5 s to import with the cached kernels
        from mbctl.kernels import mpc_state_qp_prepare  # lazy: as above

        F_s, NZ_s = qp_band_rows(qp)
        qp_args = (qp._G_x_s, F_s, qp._GzZ_s, NZ_s, qp._P)
        G_x_s, GzZ_s, P = qp_args[0], qp_args[2], qp_args[4]
    # the state and the QP's vectors in one call when the output is the angles' kinematics
    # (measured before the state: it reads the angles only, and writes y into x)
    fused = prepare is not None and not ctrl.state.linear_output
    solve_qp = _solve_qp(ctrl, updated=prepare is not None)
    every = ctrl._every
    neg_K_x = ctrl._neg_K_x
    views, segs = (ctrl.law.neg_K_x_views, ctrl.law.seg_list) if every else ((), [])
    log = ctrl.log
    status_log, us_log, it_log, slack_log, band_log = log.status, log.solve_us, log.iterations, log.slack, log.band_active
    n_log, horizon_every, snapshot = status_log.size, ctrl._horizon_every, ctrl._snapshot

    def step(k, q_meas, v_est):
        if fused:
            measure_output(q_meas)
            ctrl._k = k
            t0 = perf()
            mpc_state_qp_prepare(q_meas, v_est, neg_K_x, KzZ, k, B, G_x_s, F_s, GzZ_s, NZ_s, P)
        else:
            mpc_state(q_meas, v_est, B)
            measure_output(q_meas)
            ctrl._k = k
            t0 = perf()
            if always_qp:
                if prepare is not None:  # the optimum and the QP's vectors in one call
                    prepare(neg_K_x, KzZ, k, B, *qp_args)
                else:
                    mpc_optimum(views[segs[k // every]] if every else neg_K_x, KzZ, k, B)
        if not always_qp and mpc_fast(views[segs[k // every]] if every else neg_K_x, KzZ, k, B):
            t1 = perf()
            status, iters, slack, active = FAST_PATH, 0, 0.0, False
        else:  # u(k) too: the fast path's kernel and solve_qp write it
            status, iters, slack, active = solve_qp(k)
            t1 = perf()
        if k < n_log:
            us_log[k] = (t1 - t0) * 1e-3
            it_log[k] = iters
            status_log[k] = status
            slack_log[k] = slack
            band_log[k] = active
            if horizon_every and k % horizon_every == 0:
                snapshot(k // horizon_every)
        return u

    return step
