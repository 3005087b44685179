"""Compiled kernels of the closed loop (numba): the arithmetic between the Pinocchio calls.

The loop's unavoidable work is Pinocchio's: four ``pin.aba`` calls per RK4 substep and
the output's forward kinematics. What lies between them (the RK4 stage states, the
spring and damper force, the exact actuator lag, the encoders, the speed filter, the
velocity-form state, the unconstrained optimum and its box test, the recording rows) is
a few dozen operations on vectors of a few elements; as numpy calls each costs about
0.5 us of call overhead, so the Python loop runs at about 7x its Pinocchio floor. Here
each stretch between two Pinocchio calls is one compiled call. The kernels are generic
(any chain, any number of inputs and passive joints): they only do the linear algebra
that the numpy path does, on the same arrays, in the same order of operations, except
that the small matrix-vector products are summed in index order (numpy hands them to
BLAS): results agree with the numpy path to round-off (tested), not bit for bit.

numba is imported only here, and this module only when a run asks for the compiled
kernels (``study.kernels``; "auto" uses them for long runs, see
:func:`mbctl.simulate.resolve_kernels`): importing numba costs about 0.4 s, which a
short study does not win back. Compilation is cached on disk (numba's ``cache=True``,
in ``__pycache__`` beside this file); the first run on a machine compiles for about
ten seconds.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mbctl.kernels_layout import HEAD, MPC_HEAD

_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "boundscheck": False}


# ---------------------------------------------------------------------- plant (RK4)
# A kernel call costs about 0.1 us per argument, so the plant's state, work vectors and
# constants travel as one buffer B (its layout: mbctl.kernels_layout.PlantLayout); the
# RK4 stages are the rows [q_i | v_i | a_i] of W (4 x 3n) in it, whose views pin.aba reads.
@njit(**_JIT)
def _offsets(B):
    n = int(B[0])
    n_in = int(B[1])
    W = HEAD
    f = W + 12 * n
    b = f + n
    st = b + 3 * n
    tau = st + 2 * n
    u = tau + n_in
    KD = u + n_in
    lo = KD + 2 * n * n
    hi = lo + 2 * n
    w = hi + 2 * n
    lim = w + 4
    c = lim + n_in
    act = c + n_in
    return n, n_in, W, f, b, st, tau, u, KD, lo, hi, w, lim, c, act


@njit(**_JIT)
def _force(B, n, KD, x, brow, f):
    """f = b_i - [K D] x_i, the matrix-vector product summed in index order (x, brow, f:
    offsets into B)."""
    m = 2 * n
    for r in range(n):
        acc = 0.0
        base = KD + r * m
        for c in range(m):
            acc += B[base + c] * B[x + c]
        B[f + r] = B[brow + r] - acc


@njit(**_JIT)
def _substep_force(B):
    """The generalised force b at t, t + h/2 and t + h of one substep (the exact first-order
    actuator lag), tau advanced to t + h, and f of stage 0."""
    n, n_in, W, f, b, st, tau, u, KD, lo, hi, w, lim, c, act = _offsets(B)
    e_half, e_full = B[3], B[4]
    for j in range(n_in):
        i = int(B[act + j])
        ci = B[c + j]
        uj = B[u + j]
        tj = B[tau + j]
        d = tj - uj
        B[b + i] = ci + tj
        B[b + n + i] = ci + uj + e_half * d
        B[b + 2 * n + i] = ci + uj + e_full * d
        B[tau + j] = uj + e_full * (tj - uj)
    _force(B, n, KD, W, b, f)


@njit(**_JIT)
def plant_begin(B, u_cmd, U, T, k):
    """Start control period k: record u_cmd and the applied torque in row k of U and T,
    clip the command to the effort limit (ZOH), and prepare the first substep."""
    n, n_in, W, f, b, st, tau, u, KD, lo, hi, w, lim, c, act = _offsets(B)
    lag = B[2] != 0.0
    for j in range(n_in):
        U[k, j] = u_cmd[j]
        T[k, j] = B[tau + j]
        L = B[lim + j]
        B[u + j] = min(max(u_cmd[j], -L), L)
        if not lag:
            B[tau + j] = B[u + j]
    _substep_force(B)


@njit(**_JIT)
def _stage(B, a, i):
    """Store stage i's acceleration; x_{i+1} = s + c_i k_i and its force f (c_i = h/2, h/2,
    h for i = 0, 1, 2; b at t + h/2, t + h/2, t + h)."""
    n, n_in, W, f, b, st, tau, u, KD, lo, hi, w, lim, c, act = _offsets(B)
    h = B[5]
    coef = h if i == 2 else 0.5 * h
    row, nxt = W + 3 * n * i, W + 3 * n * (i + 1)
    for j in range(n):
        B[row + 2 * n + j] = a[j]
    for j in range(2 * n):
        B[nxt + j] = B[row + n + j] * coef + B[W + j]
    _force(B, n, KD, nxt, b + (2 if i == 2 else 1) * n, f)


@njit(**_JIT)
def plant_stage0(B, a):
    _stage(B, a, 0)


@njit(**_JIT)
def plant_stage1(B, a):
    _stage(B, a, 1)


@njit(**_JIT)
def plant_stage2(B, a):
    _stage(B, a, 2)


@njit(**_JIT)
def _final(B, a):
    """Store stage 3's acceleration and s += (h/6)(k1 + 2 k2 + 2 k3 + k4). True while every
    state is finite and within its bounds."""
    n, n_in, W, f, b, st, tau, u, KD, lo, hi, w, lim, c, act = _offsets(B)
    w0, w1, w2, w3 = B[w], B[w + 1], B[w + 2], B[w + 3]
    r3 = W + 9 * n
    for j in range(n):
        B[r3 + 2 * n + j] = a[j]
    ok = True
    for j in range(2 * n):
        x = w0 * B[W + n + j] + w1 * B[W + 4 * n + j] + w2 * B[W + 7 * n + j] + w3 * B[W + 10 * n + j]
        B[st + j] = x
        B[W + j] += x
        if not B[lo + j] <= B[W + j] <= B[hi + j]:  # NaN fails too
            ok = False
    return ok


@njit(**_JIT)
def plant_final(B, a):
    """The last substep's end (see _final)."""
    return _final(B, a)


@njit(**_JIT)
def plant_final_more(B, a):
    """A substep's end, and the next substep's force."""
    ok = _final(B, a)
    _substep_force(B)
    return ok


# ---------------------------------------------------------------------- plant (Rosenbrock)
# Shampine's Rosenbrock method of integrators.Rosenbrock.step, between the Pinocchio calls
# (pin.computeABADerivatives, then two pin.aba). Its vectors live in one buffer W (layout:
# _ros_offsets, filled by integrators.Rosenbrock.__init__); Mx holds J_q, J_v and the LU factors of
# the n x n Schur complement S = al^2 I - al J_v - J_q, piv its row pivots.
_GAM, _A21, _A31, _A32 = 0.5, 2.0, 48.0 / 25.0, 6.0 / 25.0
_C21, _C31, _C32 = -8.0, 372.0 / 25.0, 12.0 / 5.0
_C41, _C42, _C43 = -112.0 / 125.0, -54.0 / 125.0, -2.0 / 5.0
_B1, _B2, _B3, _B4 = 19.0 / 9.0, 0.5, 25.0 / 108.0, 125.0 / 108.0
_E1, _E2, _E4 = 17.0 / 54.0, 7.0 / 36.0, 125.0 / 108.0
_C1X, _C2X, _C3X, _C4X = 0.5, -1.5, 121.0 / 50.0, 29.0 / 250.0


@njit(**_JIT)
def _ros_offsets(W):
    """W = [n, n_in, h, al, 1/T, substeps, e^{-Ts/T}, err | decay (3 per substep) | s (2n) |
    y (2n) | r (2n) | G (4 x 2n) | f (n) | t (n) | dadt (n) | c (n) | kd (n) | dd (n) | lo (2n) |
    hi (2n) | tau0 | u | tau | limit | act (n_in each)]."""
    n = int(W[0])
    n_in = int(W[1])
    sub = int(W[5])
    s = 8 + 3 * sub
    y = s + 2 * n
    r = y + 2 * n
    G = r + 2 * n
    f = G + 8 * n
    t = f + n
    dadt = t + n
    c = dadt + n
    kd = c + n
    dd = kd + n
    lo = dd + n
    hi = lo + 2 * n
    tau0 = hi + 2 * n
    u = tau0 + n_in
    tau = u + n_in
    lim = tau + n_in
    act = lim + n_in
    return n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act


@njit(**_JIT)
def _ros_force(W, x, e):
    """f = c - K q - D v + P tau(t) at the state at offset x, tau(t) = u + (tau0 - u) e."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    for i in range(n):
        W[f + i] = W[c + i] - W[kd + i] * W[x + i] - W[dd + i] * W[x + n + i]
    for j in range(n_in):
        W[f + int(W[act + j])] += W[u + j] + (W[tau0 + j] - W[u + j]) * e


@njit(**_JIT)
def _ros_solve(W, Mx, piv, g):
    """G row g = (I / (gam h) - J)^{-1} r through the Schur complement (Rosenbrock._ros_solve):
    g_q = S^{-1} (r_v + al r_q - J_v r_q), g_v = al g_q - r_q; S's LU factors in Mx[2]."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    al = W[3]
    Jv, LU = Mx[1], Mx[2]
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += Jv[i, k] * W[r + k]
        W[t + i] = W[r + n + i] + al * W[r + i] - acc
    for i in range(n):  # the row pivots, then L (unit diagonal) forward, U back
        p = piv[i]
        tmp = W[t + i]
        W[t + i] = W[t + p]
        W[t + p] = tmp
    for i in range(n):
        acc = W[t + i]
        for k in range(i):
            acc -= LU[i, k] * W[t + k]
        W[t + i] = acc
    row = G + 2 * n * g
    for i in range(n - 1, -1, -1):
        acc = W[t + i]
        for k in range(i + 1, n):
            acc -= LU[i, k] * W[row + k]
        W[row + i] = acc / LU[i, i]
    for i in range(n):
        W[row + n + i] = al * W[row + i] - W[r + i]


@njit(**_JIT)
def plant_ros_begin(W, u_cmd, U, T, k):
    """Start control period k: record u_cmd and the applied torque in row k of U and T,
    clip the command (ZOH), keep tau0 and the force of the first substep's first stage."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    for j in range(n_in):
        U[k, j] = u_cmd[j]
        T[k, j] = W[tau + j]
        L = W[lim + j]
        W[u + j] = min(max(u_cmd[j], -L), L)
        W[tau0 + j] = W[tau + j]
    W[7] = 0.0
    _ros_force(W, s, W[8])


@njit(**_JIT)
def plant_ros_stage1(W, Mx, piv, j, ddq, dq, dv, Minv):
    """After pin.computeABADerivatives at the state of substep j: the Jacobian J = [[0, I],
    [J_q, J_v]] (J_q = da/dq - M^{-1} K, J_v = da/dv - M^{-1} D), S's LU factors (partial
    pivoting), d a / d t through the actuator lag, stage 1, and stage 2's state and force."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    h, al, inv_T = W[2], W[3], W[4]
    Jq, Jv, LU = Mx[0], Mx[1], Mx[2]
    for a in range(n):
        for b in range(n):
            Jq[a, b] = dq[a, b] - Minv[a, b] * W[kd + b]
            Jv[a, b] = dv[a, b] - Minv[a, b] * W[dd + b]
            LU[a, b] = -al * Jv[a, b] - Jq[a, b]
        LU[a, a] += al * al
    for k in range(n):  # LU with partial pivoting, in place
        p = k
        big = abs(LU[k, k])
        for i in range(k + 1, n):
            if abs(LU[i, k]) > big:
                big = abs(LU[i, k])
                p = i
        piv[k] = p
        if p != k:
            for b in range(n):
                tmp = LU[k, b]
                LU[k, b] = LU[p, b]
                LU[p, b] = tmp
        d = LU[k, k]
        for i in range(k + 1, n):
            m = LU[i, k] / d
            LU[i, k] = m
            for b in range(k + 1, n):
                LU[i, b] -= m * LU[k, b]
    e0 = W[8 + 3 * j]
    for i in range(n):
        acc = 0.0
        for q in range(n_in):
            acc += Minv[i, int(W[act + q])] * (-(W[tau0 + q] - W[u + q]) * e0 * inv_T)
        W[dadt + i] = acc
    for i in range(n):
        W[r + i] = W[s + n + i]
        W[r + n + i] = ddq[i] + h * _C1X * W[dadt + i]
    _ros_solve(W, Mx, piv, 0)
    for i in range(2 * n):
        W[y + i] = W[s + i] + _A21 * W[G + i]
    _ros_force(W, y, W[8 + 3 * j + 1])


@njit(**_JIT)
def plant_ros_stage2(W, Mx, piv, j, a2):
    """After pin.aba at stage 2: stage 2, and stage 3's state and force."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    h = W[2]
    for i in range(n):
        W[r + i] = W[y + n + i] + _C21 / h * W[G + i]
        W[r + n + i] = a2[i] + h * _C2X * W[dadt + i] + _C21 / h * W[G + n + i]
    _ros_solve(W, Mx, piv, 1)
    g1, g2 = G, G + 2 * n
    for i in range(2 * n):
        W[y + i] = W[s + i] + _A31 * W[g1 + i] + _A32 * W[g2 + i]
    _ros_force(W, y, W[8 + 3 * j + 2])


@njit(**_JIT)
def plant_ros_final(W, Mx, piv, j, a3):
    """After pin.aba at stage 3: stages 3 and 4, the step s += sum b_i g_i and its error
    estimate (the largest |sum e_i g_i| of q over the period in W[7]); then the next
    substep's force, or, after the last, the torque at the end of the period. True while
    every state is finite and within its bounds."""
    n, n_in, s, y, r, G, f, t, dadt, c, kd, dd, lo, hi, tau0, u, tau, lim, act = _ros_offsets(W)
    h = W[2]
    g1, g2, g3, g4 = G, G + 2 * n, G + 4 * n, G + 6 * n
    for i in range(n):
        W[r + i] = W[y + n + i] + (_C31 * W[g1 + i] + _C32 * W[g2 + i]) / h
        W[r + n + i] = a3[i] + h * _C3X * W[dadt + i] + (_C31 * W[g1 + n + i] + _C32 * W[g2 + n + i]) / h
    _ros_solve(W, Mx, piv, 2)
    for i in range(2 * n):
        W[r + i] = (_C41 * W[g1 + i] + _C42 * W[g2 + i] + _C43 * W[g3 + i]) / h
    for i in range(n):
        W[r + i] += W[y + n + i]
        W[r + n + i] += a3[i] + h * _C4X * W[dadt + i]
    _ros_solve(W, Mx, piv, 3)
    ok = True
    err = W[7]
    for i in range(2 * n):
        W[s + i] += _B1 * W[g1 + i] + _B2 * W[g2 + i] + _B3 * W[g3 + i] + _B4 * W[g4 + i]
        if not W[lo + i] <= W[s + i] <= W[hi + i]:  # NaN fails too
            ok = False
    for i in range(n):
        e = abs(_E1 * W[g1 + i] + _E2 * W[g2 + i] + _E4 * W[g4 + i])
        if e > err:
            err = e
    W[7] = err
    if j + 1 < int(W[5]):
        _ros_force(W, s, W[8 + 3 * (j + 1)])
    else:
        for q in range(n_in):
            W[tau + q] = W[u + q] + (W[tau0 + q] - W[u + q]) * W[6]
    return ok


# ---------------------------------------------------------------------- sensors
@njit(**_JIT)
def sensors_measure(q, B, s, X, M, k):
    """Encoders (round half to even, as np.rint), the backward difference and the speed
    filter (transposed direct form II). B = [n, m, 0, 1/Ts | b (m+1) | a (m+1) |
    resolution (n) | q_prev (n) | meas (2n) | z (m x n)], m the filter order (0: none;
    see Sensors), one encoder count per joint (0: not quantised).
    Writes meas = [q_meas; v_est], and row k of the recordings X ([q; v], the true state
    s) and M (meas)."""
    n = int(B[0])
    m = int(B[1])
    inv_ts = B[3]
    fb, fa = 4, 4 + m + 1
    res_at = 4 + 2 * (m + 1)
    q_prev = res_at + n
    meas = q_prev + n
    z = meas + 2 * n
    for j in range(2 * n):
        X[k, j] = s[j]
    for j in range(n):
        res = B[res_at + j]
        qm = np.rint(q[j] / res) * res if res > 0 else q[j]
        x = (qm - B[q_prev + j]) * inv_ts
        B[q_prev + j] = qm
        B[meas + j] = qm
        if m == 0:
            y = x
        else:
            y = B[fb] * x + B[z + j]
            for i in range(m - 1):
                B[z + i * n + j] = B[fb + i + 1] * x - B[fa + i + 1] * y + B[z + (i + 1) * n + j]
            B[z + (m - 1) * n + j] = B[fb + m] * x - B[fa + m] * y
        B[meas + n + j] = y
    for j in range(2 * n):
        M[k, j] = B[meas + j]


# ---------------------------------------------------------------------- controller
# The controller's vectors are views of one buffer (mbctl.kernels_layout.MPCLayout).
@njit(**_JIT)
def _mpc_offsets(B):
    n = int(B[0])
    n_in = int(B[1])
    nU = int(B[2])
    n_aug = int(B[3])
    q0 = MPC_HEAD
    xd = q0 + n
    xd_prev = xd + 2 * n
    x = xd_prev + 2 * n
    dU = x + n_aug
    u = dU + nU
    u_prev = u + n_in
    u_min = u_prev + n_in
    u_max = u_min + n_in
    return n, n_in, nU, n_aug, q0, xd, xd_prev, x, dU, u, u_prev, u_min, u_max


@njit(**_JIT)
def _optimum(neg_K_x, KzZ, k, B):
    """dU* = K_z z(k) - K_x x into the buffer's dU (K_z z(k) is row k of KzZ)."""
    n, n_in, nU, n_aug, q0, xd, xd_prev, x, dU, u, u_prev, u_min, u_max = _mpc_offsets(B)
    for r in range(nU):
        acc = 0.0
        for c in range(n_aug):
            acc += neg_K_x[r, c] * B[x + c]
        B[dU + r] = acc + KzZ[k, r]
    return n_in, nU, dU, u, u_prev, u_min, u_max, x


@njit(**_JIT)
def mpc_state(q_meas, v_est, B):
    """x_d(k) - x_d(k-1) of the velocity-form state, from the sensors' angles and speeds."""
    n, n_in, nU, n_aug, q0, xd, xd_prev, x, dU, u, u_prev, u_min, u_max = _mpc_offsets(B)
    for j in range(n):
        B[xd + j] = q_meas[j] - B[q0 + j]
        B[xd + n + j] = v_est[j]
    for j in range(2 * n):
        B[x + j] = B[xd + j] - B[xd_prev + j]
        B[xd_prev + j] = B[xd + j]


@njit(**_JIT)
def mpc_fast(neg_K_x, KzZ, k, B):
    """dU* = K_z z(k) - K_x x (K_z z(k) is row k of KzZ) and its box test over the control
    horizon (eq. 8). When it holds, u(k) = u(k-1) + dU*_0 goes to u and u_prev and the
    result is True; else a QP is due."""
    n_in, nU, dU, u, u_prev, u_min, u_max, x = _optimum(neg_K_x, KzZ, k, B)
    nc = nU // n_in
    for j in range(n_in):
        cum = 0.0
        for i in range(nc):
            cum += B[dU + i * n_in + j]  # the cumulative sum of du, then u(k-1) + it
            if not B[u_min + j] <= cum + B[u_prev + j] <= B[u_max + j]:  # NaN fails too
                return False
    for j in range(n_in):
        B[u + j] = B[u_prev + j] + B[dU + j]
        B[u_prev + j] = B[u + j]
    return True


@njit(**_JIT)
def mpc_optimum(neg_K_x, KzZ, k, B):
    """dU* = K_z z(k) - K_x x only (a controller that solves its QP on every step)."""
    _optimum(neg_K_x, KzZ, k, B)


# ---------------------------------------------------------------------- the QP (mbctl.qp)
# MPCQP's buffer P = [nU, nz, rows, m, band | g (nz) | l (rows) | u (rows) | u_min, u_max
# (nU each)]: the box rows come first, then the band's lower rows (m) and upper rows (m).
QP_HEAD = 5


@njit(**_JIT)
def _qp_update(G_x_s, F_s, GzZ_s, NZ_s, k, x, xo, u_prev, uo, n_in, P):
    """g, l and u of step k (MPCQP.update): g = (G_x x - G_z z(k)) / scale on dU, the box
    rows u_min - u(k-1) <= L dU <= u_max - u(k-1) (eq. 8), and the band rows' bounds
    sigma (e_free -+ band). x and u(k-1) are at offsets xo and uo of their arrays."""
    nU, n_aug = G_x_s.shape
    nz = int(P[1])
    rows = int(P[2])
    m = int(P[3])
    band = P[4]
    g = QP_HEAD
    lo = g + nz
    up = lo + rows
    umin = up + rows
    umax = umin + nU
    for r in range(nU):
        acc = 0.0
        for c in range(n_aug):
            acc += G_x_s[r, c] * x[xo + c]
        P[g + r] = acc + GzZ_s[k, r]
        j = r % n_in
        P[lo + r] = P[umin + r] - u_prev[uo + j]
        P[up + r] = P[umax + r] - u_prev[uo + j]
    for r in range(m):
        acc = 0.0
        for c in range(n_aug):
            acc += F_s[r, c] * x[xo + c]
        eb = NZ_s[k, r] - acc
        P[lo + nU + r] = eb - band
        P[up + nU + m + r] = eb + band


@njit(**_JIT)
def qp_update(G_x_s, F_s, GzZ_s, NZ_s, k, x, u_prev, P):
    """MPCQP.update for the state x(k) and the input u(k-1)."""
    _qp_update(G_x_s, F_s, GzZ_s, NZ_s, k, x, 0, u_prev, 0, u_prev.shape[0], P)


@njit(**_JIT)
def mpc_qp_prepare(neg_K_x, KzZ, k, B, G_x_s, F_s, GzZ_s, NZ_s, P):
    """A controller that solves its QP on every step: dU* = K_z z(k) - K_x x (its
    fallback) and the QP's g, l and u, in one call (B: the controller's buffer)."""
    n_in, nU, dU, u, u_prev, u_min, u_max, x = _optimum(neg_K_x, KzZ, k, B)
    _qp_update(G_x_s, F_s, GzZ_s, NZ_s, k, B, x, B, u_prev, n_in, P)


@njit(**_JIT)
def mpc_state_qp_prepare(q_meas, v_est, neg_K_x, KzZ, k, B, G_x_s, F_s, GzZ_s, NZ_s, P):
    """mpc_state, then mpc_qp_prepare, in one call (the output y is in x already)."""
    mpc_state(q_meas, v_est, B)
    mpc_qp_prepare(neg_K_x, KzZ, k, B, G_x_s, F_s, GzZ_s, NZ_s, P)


@njit(**_JIT)
def mpc_qp_accept(z, B, C_band, P, tol):
    """A step whose QP was solved (MPCController._solve_qp and the step's end): dU = the
    first nU entries of the solution z and u(k) = u(k-1) + dU_0 into the controller's
    buffer B; returns (the largest slack, 0 without one; whether a band row binds)."""
    n, n_in, nU, n_aug, q0, xd, xd_prev, x, dU, u, u_prev, u_min, u_max = _mpc_offsets(B)
    for r in range(nU):
        B[dU + r] = z[r]
    for j in range(n_in):
        B[u + j] = B[u_prev + j] + B[dU + j]
        B[u_prev + j] = B[u + j]
    nz = int(P[1])
    slack = 0.0
    if nz > nU:
        slack = z[nU]
        for r in range(nU + 1, nz):
            if z[r] > slack:
                slack = z[r]
    return slack, _band_binds(C_band, z, P, tol)


@njit(**_JIT)
def _band_binds(C_band, z, P, tol):
    """Whether a band row binds at the solution z (MPCQP.band_active)."""
    nU = int(P[0])
    nz = int(P[1])
    rows = int(P[2])
    m = int(P[3])
    lo = QP_HEAD + nz
    up = lo + rows
    for r in range(2 * m):
        acc = 0.0
        for c in range(nz):
            acc += C_band[r, c] * z[c]
        if r < m:
            if acc <= P[lo + nU + r] + tol:
                return True
        elif acc >= P[up + nU + r] - tol:
            return True
    return False
