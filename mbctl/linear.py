"""Stage 2: the linear model about an equilibrium (paper eq. 2-3).

    Me q'' + De q' + Ke (q - q0) = P (u - u0)                              (eq. 2)
    x_d(k+1) = Ad x_d(k) + Bd u(k),   y(k) = Cd x_d(k),   x_d = [q - q0; q']   (eq. 3)

Me, De, Ke come from ``pin.computeRNEADerivatives`` (dtau/dq, dtau/dv, M) plus the springs
and viscous damping of the sidecar; Ad, Bd are the zero-order hold of (Ac, Bc) at Ts, a
block matrix exponential (:func:`zoh`, checked against ``scipy.signal.cont2discrete``). Cd is the frame-Jacobian row of each output axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl.errors import RobotError
from mbctl.robot import Robot

EQUILIBRIUM_TOL = 1e-9  # N m: largest passive residual accepted as an equilibrium


@dataclass(frozen=True)
class Mode:
    """One vibration mode of the continuous model."""

    freq_hz: float  # undamped natural frequency |lambda| / 2 pi [Hz]
    damping_ratio: float  # -Re(lambda) / |lambda| [-]


@dataclass(frozen=True)
class LinearModel:
    """The linearised arm, continuous and ZOH-discretised at ``ts`` [s]."""

    robot: Robot
    q0: np.ndarray  # linearisation point [rad]
    u0: np.ndarray  # actuator torque that holds q0 [N m]
    y0: np.ndarray  # outputs at q0 [m]
    Me: np.ndarray
    De: np.ndarray
    Ke: np.ndarray
    P: np.ndarray
    Ac: np.ndarray
    Bc: np.ndarray
    Cc: np.ndarray
    ts: float
    Ad: np.ndarray
    Bd: np.ndarray
    Cd: np.ndarray

    @property
    def n(self) -> int:
        return self.Me.shape[0]

    @property
    def n_in(self) -> int:
        return self.P.shape[1]

    @property
    def n_out(self) -> int:
        return self.Cc.shape[0]

    # ------------------------------------------------------------------ modal facts
    def poles(self) -> np.ndarray:
        """Eigenvalues of Ac [rad/s], sorted by magnitude."""
        lam = np.linalg.eigvals(self.Ac)
        return lam[np.lexsort((lam.imag, np.abs(lam)))]

    def modes(self) -> list[Mode]:
        """Oscillatory modes (one per complex pair), lowest first."""
        out = []
        for lam in self.poles():
            if lam.imag > 1e-9:
                w = abs(lam)
                out.append(Mode(freq_hz=w / (2 * np.pi), damping_ratio=-lam.real / w))
        return sorted(out, key=lambda m: m.freq_hz)

    def rigid_body_modes(self) -> int:
        """Number of zero eigenvalues of Ac (free coordinates, each counts two)."""
        scale = max(1.0, np.abs(self.Ac).max())
        return int(np.sum(np.abs(self.poles()) < 1e-9 * scale))

    def channel_zeros(self, i_in: int, i_out: int) -> np.ndarray:
        """Transmission zeros [rad/s] of the SISO channel u_i -> y_j."""
        return invariant_zeros(self.Ac, self.Bc[:, [i_in]], self.Cc[[i_out], :])

    def zeros(self) -> np.ndarray:
        """Transmission zeros of the square system u -> y [rad/s]."""
        return invariant_zeros(self.Ac, self.Bc, self.Cc)

    def non_minimum_phase(self) -> bool:
        """True if any transmission zero lies in the open right half plane."""
        z = self.zeros()
        return bool(np.any(z.real > 1e-9 * max(1.0, np.abs(z).max(initial=1.0))))


def invariant_zeros(A, B, C, D=None) -> np.ndarray:
    """Finite invariant zeros of (A, B, C, D), from the Rosenbrock pencil (square systems)."""
    from scipy.linalg import eigvals

    n, m = B.shape
    p = C.shape[0]
    if p != m:
        raise ValueError("invariant_zeros needs a square system (n_out = n_in)")
    D = np.zeros((p, m)) if D is None else D
    top = np.hstack([A, B])
    bottom = np.hstack([C, D])
    pencil = np.vstack([top, bottom])
    E = np.zeros_like(pencil)
    E[:n, :n] = np.eye(n)
    lam = eigvals(pencil, E)
    # Infinite zeros come out of the QZ as huge finite values: drop anything far beyond
    # the system's own time scales.
    scale = max(1.0, np.abs(np.linalg.eigvals(A)).max(initial=0.0))
    finite = lam[np.isfinite(lam) & (np.abs(lam) < 1e5 * scale)]
    return finite[np.lexsort((finite.imag, finite.real))]


def zoh(Ac: np.ndarray, Bc: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: expm([[Ac, Bc], [0, 0]] ts) = [[Ad, Bd], [0, I]]
    (what ``scipy.signal.cont2discrete(..., method="zoh")`` computes, without importing
    scipy.signal, which costs about a second of start-up)."""
    from scipy.linalg import expm

    n, m = Bc.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = Ac
    block[:n, n:] = Bc
    E = expm(block * ts)
    return E[:n, :n].copy(), E[:n, n:].copy()


def linearize(
    robot: Robot, q0=None, ts: float = 0.001, *, find_equilibrium: bool = False
) -> LinearModel:
    """Linearise ``robot`` about the equilibrium ``q0`` [rad] and discretise at ``ts`` [s].

    A point that is not an equilibrium is an error that reports the residual torque,
    unless ``find_equilibrium`` is set: then the passive joints are solved for balance
    with the actuated joints held at ``q0``.
    """
    import pinocchio as pin

    if not ts > 0:
        raise RobotError(f"ts = {ts} s; expected a positive sample time")
    q0 = robot.default_q0() if q0 is None else np.asarray(q0, float)
    if q0.shape != (robot.n,):
        raise RobotError(
            f"q0 has {q0.size} values; expected {robot.n} ({', '.join(robot.joint_names)})"
        )
    if find_equilibrium:
        q0 = robot.find_equilibrium(q0)
    u0, residual = robot.static_residual(q0)
    if np.abs(residual).max() > EQUILIBRIUM_TOL:
        worst = int(np.argmax(np.abs(residual)))
        raise RobotError(
            f"q0 = {np.round(q0, 6).tolist()} is not an equilibrium: joint "
            f"{robot.joint_names[worst]!r} has a residual {'force' if robot.unit(worst, 'effort') == 'N' else 'torque'} "
            f"of {residual[worst]:.4g} {robot.unit(worst, 'effort')} "
            "that no actuator can hold; give an equilibrium, or solve the passive joints for balance "
            "with --find-equilibrium (study key study.find_equilibrium = true)"
        )
    model = robot.model
    data = model.createData()
    n = robot.n
    zeros = np.zeros(n)
    pin.computeRNEADerivatives(model, data, q0, zeros, zeros)
    M = np.triu(data.M) + np.triu(data.M, 1).T
    Me = M
    Ke = np.array(data.dtau_dq) + robot.K
    De = np.array(data.dtau_dv) + robot.D
    P = robot.P
    Minv = np.linalg.inv(Me)
    Ac = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ Ke, -Minv @ De]])
    Bc = np.vstack([np.zeros((n, robot.n_in)), Minv @ P])
    J = robot.output_jacobian(q0)
    Cc = np.hstack([J, np.zeros_like(J)])
    Ad, Bd = zoh(Ac, Bc, ts)
    Cd = Cc
    return LinearModel(
        robot=robot,
        q0=q0,
        u0=u0,
        y0=robot.outputs(q0),
        Me=Me,
        De=De,
        Ke=Ke,
        P=P,
        Ac=Ac,
        Bc=Bc,
        Cc=Cc,
        ts=float(ts),
        Ad=np.asarray(Ad),
        Bd=np.asarray(Bd),
        Cd=np.asarray(Cd),
    )
