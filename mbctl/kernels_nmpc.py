"""Compiled kernels of the nonlinear MPC (:mod:`mbctl.nmpc`): the linear algebra between
the Pinocchio calls of one real-time iteration.

Every model quantity comes from Pinocchio (``pin.computeABADerivatives``: the acceleration,
its partial derivatives and M^-1 at each shooting node; the frame placements and
Jacobians of the outputs). What these kernels do with them is small dense algebra on a
few-element state: the discretisation of each interval, the condensing of the shooting
nodes onto the control moves, the Gauss-Newton Hessian and gradient, a Cholesky solve,
and the update and shift of the guess. As numpy calls each of these costs about 0.5-1 us
of call overhead per node; here each stretch is one compiled call.

Discretisation of interval j (length dt, linearised at the node (x_j, u_j)):

    f_j = [v_j; a_j],  A_j = [[0, I], [da/dq - M^-1 K, da/dv - M^-1 D]],  B_j = [0; M^-1 P]
    Psi_j = dt phi_1(A_j dt),  phi_1(Z) = sum_i Z^i / (i + 1)!   (Horner, to ``order``)
    F(x_j, u_j) = x_j + Psi_j f_j,  Ad_j = I + Psi_j A_j,  Bd_j = Psi_j B_j

(the exponential-Euler step: exact for a linear arm, and second order in dt otherwise).

Scaling and squaring (``squarings`` = s > 0, for an interval long against the arm's
fastest mode): the series is summed for h = dt / 2^s, and Psi doubled s times by
Psi(2h) = (I + e^{Ah}) Psi(h), e^{Ah} = I + Psi(h) A, exactly as the integral
Psi(t) = int_0^t e^{A tau} d tau doubles. The truncated series alone diverges once
|lambda| dt is well above 1 (chain8's 695 rad/s pole over 84 ms: 58); with s chosen so
that |lambda| h <= 1/2 it is accurate to the series' truncation at h. s = 0 is the plain
series, operation for operation.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy", "boundscheck": False}


@njit(**_JIT)
def nmpc_torques(X, Um, blk, dhat, act, K, D, c, TAU):
    """TAU[j] = c - K q_j - D v_j + P (u_blk(j) + dhat): the generalised force that ABA
    takes at node j (springs, damping, the move of interval j and the disturbance)."""
    N = TAU.shape[0]
    n = TAU.shape[1]
    n_in = act.shape[0]
    for j in range(N):
        for r in range(n):
            acc = c[r]
            for s in range(n):
                acc -= K[r, s] * X[j, s] + D[r, s] * X[j, n + s]
            TAU[j, r] = acc
        b = blk[j]
        for i in range(n_in):
            TAU[j, act[i]] += Um[b, i] + dhat[i]


@njit(**_JIT)
def discretise(x, acc, dq, dv, mi, act, K, D, dt, order, squarings, A, T, Psi, Ad, Bd, F):
    """Psi, Ad, Bd and F = x + Psi f of one interval (see the module docstring: the series
    to ``order`` over dt / 2^squarings, doubled ``squarings`` times); A, T work."""
    nx = x.shape[0]
    n = nx // 2
    n_in = act.shape[0]
    for r in range(nx):  # A = [[0, I], [dq - Minv K, dv - Minv D]]
        for s in range(nx):
            A[r, s] = 0.0
    for r in range(n):
        A[r, n + r] = 1.0
        for s in range(n):
            aq = dq[r, s]
            av = dv[r, s]
            for t in range(n):
                aq -= mi[r, t] * K[t, s]
                av -= mi[r, t] * D[t, s]
            A[n + r, s] = aq
            A[n + r, n + s] = av
    h = dt
    for _ in range(squarings):
        h *= 0.5
    for r in range(nx):  # Horner: T = I; T = I + (A h / (i + 1)) T, i = order .. 1
        for s in range(nx):
            Psi[r, s] = 1.0 if r == s else 0.0
    for i in range(order, 0, -1):
        f = h / (i + 1)
        for r in range(nx):
            for s in range(nx):
                a = 0.0
                for t in range(nx):
                    a += A[r, t] * Psi[t, s]
                T[r, s] = (1.0 if r == s else 0.0) + f * a
        for r in range(nx):
            for s in range(nx):
                Psi[r, s] = T[r, s]
    for r in range(nx):
        for s in range(nx):
            Psi[r, s] *= h
    for _ in range(squarings):  # Psi(2h) = (I + E) Psi(h), E = I + Psi(h) A (Ad as E's work)
        for r in range(nx):
            for s in range(nx):
                a = 1.0 if r == s else 0.0
                for t in range(nx):
                    a += Psi[r, t] * A[t, s]
                Ad[r, s] = a
        for r in range(nx):
            for s in range(nx):
                a = Psi[r, s]
                for t in range(nx):
                    a += Ad[r, t] * Psi[t, s]
                T[r, s] = a
        for r in range(nx):
            for s in range(nx):
                Psi[r, s] = T[r, s]
    for r in range(nx):  # Ad = I + Psi A, Bd = Psi[:, n:] Minv[:, act], F = x + Psi [v; acc]
        for s in range(nx):
            a = 1.0 if r == s else 0.0
            for t in range(nx):
                a += Psi[r, t] * A[t, s]
            Ad[r, s] = a
        for i in range(n_in):
            a = 0.0
            for t in range(n):
                a += Psi[r, n + t] * mi[t, act[i]]
            Bd[r, i] = a
        a = x[r]
        for t in range(n):
            a += Psi[r, t] * x[n + t] + Psi[r, n + t] * acc[t]
        F[r] = a


@njit(**_JIT)
def _row_term(H, g, srow, w, v0):
    """H += w s[:nU] s', g += w s[:nU] v0 for one scalar residual v0 + s z of weight w
    (z = [dU; dx0; dd]: only the rows of dU are kept, H is nU x nZ)."""
    nU, nZ = H.shape
    for a in range(nU):
        sa = w * srow[a]
        if sa == 0.0:
            continue
        g[a] += sa * v0
        for b in range(nZ):
            H[a, b] += sa * srow[b]


@njit(**_JIT)
def nmpc_condense(X, Um, blk, ACC, DQ, DV, MI, Y, CJ, Rg, Qw, pas, Wp, Wq, q_rest, Rw, u_prev,
                  act, K, D, dt, order, squarings, Xaff, S, H, g, A, T, Psi, Ad, Bd, F, grow):
    """The Gauss-Newton QP of one real-time iteration, condensed onto the moves dU, with
    its dependence on the feedback's correction of the first node and of the disturbance.

    Shooting nodes X[0..N] (X[0] the predicted state), moves Um (interval j uses move
    blk[j]); per interval the Pinocchio results ACC, DQ, DV, MI; per node i = 1..N (row
    i - 1) the outputs Y, their Jacobians CJ (dy/dq), the reference Rg and the weights Qw,
    Wp (passive speeds), Wq (passive angles about q_rest). The variables are
    z = [dU; dx0; dd] (nZ = nU + nx + n_in): the moves' increments, the correction of X[0]
    and of the input disturbance that the measurement brings. Writes the affine
    prediction dX_i = Xaff[i] + S[i] z (the linear model, with the gaps between the nodes;
    S[0] = [0, I, 0]) and the QP in dU at the given (dx0, dd)

        1/2 dU' H[:, :nU] dU + (g + H[:, nU:] [dx0; dd])' dU

    with Rw on the increments of the moves from u_prev. H is nU x nZ; grow: a work row of
    nZ."""
    N = blk.shape[0]
    nx = X.shape[1]
    n = nx // 2
    n_in = act.shape[0]
    nU, nZ = H.shape
    n_out = Y.shape[1]
    n_p = pas.shape[0]
    for r in range(nx):
        Xaff[0, r] = 0.0
        for s in range(nZ):
            S[0, r, s] = 0.0
        S[0, r, nU + r] = 1.0
    cd = nU + nx  # the disturbance's columns: an input on every interval
    for j in range(N):
        discretise(X[j], ACC[j], DQ[j], DV[j], MI[j], act, K, D, dt, order, squarings, A, T, Psi, Ad, Bd, F)
        col = blk[j] * n_in
        for r in range(nx):
            a = F[r] - X[j + 1, r]  # the gap of interval j
            for t in range(nx):
                a += Ad[r, t] * Xaff[j, t]
            Xaff[j + 1, r] = a
            for s in range(nZ):
                a = 0.0
                for t in range(nx):
                    a += Ad[r, t] * S[j, t, s]
                S[j + 1, r, s] = a
            for i in range(n_in):
                S[j + 1, r, col + i] += Bd[r, i]
                S[j + 1, r, cd + i] += Bd[r, i]
    for r in range(nU):
        g[r] = 0.0
        for s in range(nZ):
            H[r, s] = 0.0
    for i in range(1, N + 1):
        row = i - 1
        for o in range(n_out):
            w = Qw[row, o]
            if w == 0.0:
                continue
            e0 = Y[row, o] - Rg[row, o]
            for t in range(n):
                e0 += CJ[row, o, t] * Xaff[i, t]
            for s in range(nZ):
                a = 0.0
                for t in range(n):
                    a += CJ[row, o, t] * S[i, t, s]
                grow[s] = a
            _row_term(H, g, grow, w, e0)
        for p in range(n_p):
            jp = pas[p]
            wv = Wp[row, p]
            if wv != 0.0:
                _row_term(H, g, S[i, n + jp], wv, X[i, n + jp] + Xaff[i, n + jp])
            wa = Wq[row, p]
            if wa != 0.0:
                _row_term(H, g, S[i, jp], wa, X[i, jp] + Xaff[i, jp] - q_rest[p])
    nM = nU // n_in
    for b in range(nM):
        for c in range(n_in):
            idx = b * n_in + c
            prev = u_prev[c] if b == 0 else Um[b - 1, c]
            d0 = Um[b, c] - prev
            w = Rw[c]
            H[idx, idx] += w
            g[idx] += w * d0
            if b > 0:
                H[idx, idx - n_in] -= w
                H[idx - n_in, idx] -= w
                H[idx - n_in, idx - n_in] += w
                g[idx - n_in] -= w * d0


@njit(**_JIT)
def nmpc_factor(H, Lw):
    """The Cholesky factor Lw of H[:, :nU] (the preparation phase); False when H is not
    positive definite (or not finite)."""
    nU = Lw.shape[0]
    for j in range(nU):
        s = H[j, j]
        for k in range(j):
            s -= Lw[j, k] * Lw[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        Lw[j, j] = d
        for i in range(j + 1, nU):
            s = H[i, j]
            for k in range(j):
                s -= Lw[i, k] * Lw[j, k]
            Lw[i, j] = s / d
    return True


@njit(**_JIT)
def nmpc_feedback(H, g, Lw, z, gf, lo, hi):
    """The feedback phase: with z[nU:] = [dx0; dd] given, gf = g + H[:, nU:] z[nU:] (the
    gradient at the measured state) and z[:nU] = dU = -H^-1 gf by the factor Lw. True when
    dU meets the box lo <= dU <= hi (then it is the QP's solution: the problem is strictly
    convex)."""
    nU, nZ = H.shape
    for i in range(nU):
        a = g[i]
        for s in range(nU, nZ):
            a += H[i, s] * z[s]
        gf[i] = a
    for i in range(nU):  # L w = -gf
        s = -gf[i]
        for k in range(i):
            s -= Lw[i, k] * z[k]
        z[i] = s / Lw[i, i]
    for i in range(nU - 1, -1, -1):  # L' dU = w
        s = z[i]
        for k in range(i + 1, nU):
            s -= Lw[k, i] * z[k]
        z[i] = s / Lw[i, i]
    ok = True
    for i in range(nU):
        if not (lo[i] <= z[i] <= hi[i]):
            ok = False
    return ok


@njit(**_JIT)
def nmpc_box(Um, u_min, u_max, lo, hi):
    """The box on the moves as bounds on dU: u_min - Um <= dU <= u_max - Um."""
    nM, n_in = Um.shape
    for b in range(nM):
        for c in range(n_in):
            lo[b * n_in + c] = u_min[c] - Um[b, c]
            hi[b * n_in + c] = u_max[c] - Um[b, c]


@njit(**_JIT)
def nmpc_update(X, Um, Xaff, S, z, Y, CJ, Ypred):
    """The full Gauss-Newton step, z = [dU; dx0; dd]: Um += dU, X_i += Xaff[i] + S[i] z
    (X[0] += dx0); Ypred[i - 1], the predicted outputs at nodes 1..N (linearised about
    the old nodes)."""
    N1, nx = X.shape
    n = nx // 2
    nM, n_in = Um.shape
    nZ = z.shape[0]
    n_out = Y.shape[1]
    for i in range(N1):
        for r in range(nx):
            a = Xaff[i, r]
            for s in range(nZ):
                a += S[i, r, s] * z[s]
            Xaff[i, r] = a  # now dX_i
    for i in range(1, N1):
        for o in range(n_out):
            a = Y[i - 1, o]
            for t in range(n):
                a += CJ[i - 1, o, t] * Xaff[i, t]
            Ypred[i - 1, o] = a
    for i in range(N1):
        for r in range(nx):
            X[i, r] += Xaff[i, r]
    for b in range(nM):
        for c in range(n_in):
            Um[b, c] += z[b * n_in + c]


@njit(**_JIT)
def nmpc_shift(X, Um, alpha):
    """Warm start of the next step, one control period later: the nodes and moves
    interpolated a fraction alpha = Ts / dt of an interval ahead (the last ones held)."""
    N1, nx = X.shape
    for i in range(N1 - 1):
        for r in range(nx):
            X[i, r] += alpha * (X[i + 1, r] - X[i, r])
    nM, n_in = Um.shape
    for b in range(nM - 1):
        for c in range(n_in):
            Um[b, c] += alpha * (Um[b + 1, c] - Um[b, c])


@njit(**_JIT)
def nmpc_predict(x, acc, dq, dv, mi, act, K, D, dt, order, squarings, A, T, Psi, Ad, Bd, F):
    """F = x + Psi f: one exponential-Euler step of the arm from x (the estimator's
    prediction); Ad, Bd are written as well."""
    discretise(x, acc, dq, dv, mi, act, K, D, dt, order, squarings, A, T, Psi, Ad, Bd, F)
