"""The velocity-form MPC's law: its gains and their schedule, as one object.

With the input box inactive the controller's optimum is linear (eq. 7 and the cost terms of
:mod:`mbctl.costs`):

    dU*(k) = K_z z(k) - K_x x(k) - K_o o(k),   K = H^-1 G

and the QP's gradient g(k) = G_x x(k) - G_z z(k) + G_o o(k). The reference state z(k) of
every step is known before the run, so its parts K_z z(k) and -G_z z(k) are tabulated once
(``KzZ``, ``GzZ``): per step only x(k) and the angle terms' offset o(k) change.

Beyond the paper, the gains can change along the plan: a prediction model relinearised
every ``relinearize_every`` steps at the planned pose of half a horizon ahead, or a cost
term whose weights switch on as the plan's final rest comes into the horizon (a
``scheduled`` term). The law then holds one :class:`Segment` per distinct segment, and
tables that give each step its segment's gains without allocating.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl.costs import Prediction
from mbctl.errors import ConfigError
from mbctl.feedback import Gains, LinearFeedback
from mbctl.linear import LinearModel, linearize
from mbctl.references import ReferenceModel
from mbctl.velocity import VelocityForm


@dataclass(frozen=True)
class Segment:
    """The law of one segment of a scheduled controller (see ``MPCConfig.relinearize_every``):
    its linear model, the gains of dU* = K_z z - K_x x - K_o o and the QP's H, G_x, G_z and
    G_o (unscaled), with o = q[offset_joints] - o_ref (the angle terms' offsets)."""

    lm: LinearModel
    K_x: np.ndarray
    K_z: np.ndarray
    H: np.ndarray
    G_x: np.ndarray
    G_z: np.ndarray
    K_o: np.ndarray
    G_o: np.ndarray
    o_ref: np.ndarray


def _francis(A, B, C, A_z, C_z):
    """(Pi, Gamma) of Pi A_z = A Pi + B Gamma, C Pi = C_z (a Kronecker solve), or None."""
    na, m, p, nz = A.shape[0], B.shape[1], C.shape[0], A_z.shape[0]
    Iz = np.eye(nz)
    M = np.block([[np.kron(A_z.T, np.eye(na)) - np.kron(Iz, A), -np.kron(Iz, B)],
                  [np.kron(Iz, C), np.zeros((p * nz, m * nz))]])
    rhs = np.concatenate([np.zeros(na * nz), np.asarray(C_z, float).ravel(order="F")])
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    if np.linalg.norm(M @ sol - rhs) > 1e-8 * max(1.0, np.linalg.norm(rhs)):
        return None
    return sol[: na * nz].reshape((na, nz), order="F"), sol[na * nz :].reshape((m, nz), order="F")


def regulator_plan(vf: VelocityForm, A_z: np.ndarray, C_z: np.ndarray, Nc: int, move_steps: int = 1,
                   Z: np.ndarray | None = None):
    """(Pi, Gamma, P): the regulator (Francis) equations of the velocity-form model
    x+ = A x + B du, y = C x and the reference model z+ = A_z z, r = C_z z,

        Pi A_z = A Pi + B Gamma,   C Pi = C_z,

    solved as one Kronecker system (column-major vec), and the moves' plan dU_plan = P z:
    move 0 plans Gamma z(k), move j >= 1 the sum of Gamma A_z^i z(k) over the samples
    i = (j-1) m + 1 .. j m it is the increment of (m = move_steps). Along x = Pi z, du =
    Gamma z the model's output is C_z z exactly. A ConfigError when the equations have no
    solution (an eigenvalue of A_z at a transmission zero of the velocity form), also on
    the subspace that the reference states ``Z`` (rows) span, when they are given."""
    A, B, C = vf.A, vf.B, vf.C
    m, nz = B.shape[1], A_z.shape[0]
    Iz = np.eye(nz)
    found = _francis(A, B, C, A_z, C_z)
    if found is None and Z is not None:
        # a DMD model maps the directions its data never visits (a channel that does not
        # move: its speed and acceleration always 0) to 0, an eigenvalue at the velocity
        # form's zero at z = 0: solve on the visited subspace z = V w, and plan nothing
        # off it (Pi, Gamma zero there)
        U, sv, _ = np.linalg.svd(np.asarray(Z, float).T, full_matrices=False)
        V = U[:, sv > 1e-9 * sv[0]] if sv.size and sv[0] > 0 else U[:, :0]
        sub = _francis(A, B, C, V.T @ A_z @ V, C_z @ V) if V.shape[1] else None
        found = None if sub is None else (sub[0] @ V.T, sub[1] @ V.T)
    if found is None:
        raise ConfigError("mpc.feedforward = \"regulator\": the regulator equations have no solution for this "
                          "reference model (one of its modes is a transmission zero of the arm); use \"none\"")
    Pi, Gamma = found
    P = np.zeros((m * Nc, nz))
    Az_i = Iz.copy()  # A_z^i
    P[:m] = Gamma
    for j in range(1, Nc):
        acc = np.zeros((m, nz))
        for _ in range(move_steps):
            Az_i = A_z @ Az_i
            acc += Gamma @ Az_i
        P[j * m : (j + 1) * m] = acc
    return Pi, Gamma, P


def rest_start(reference: ReferenceModel) -> int:
    """The first step of the plan's final rest: r(k) equals the final value for every
    k >= it (the plan is sampled past the run's end, so the rest is always seen)."""
    r = reference.r.reshape(reference.r.shape[0], -1)
    moving = np.flatnonzero(np.any(np.abs(r - r[-1]) > 1e-12, axis=1))
    return int(moving[-1]) + 1 if moving.size else 0


class MPCLaw:
    """The gains of one controller: at the model's q0, and per segment when scheduled.

    lm, reference, config: the controller's model, reference model and [mpc] tuning; terms:
    its cost terms. banded: the controller has bench2's output band (which takes neither a
    schedule nor an angle term's offset).

    Attributes: ``vf``, ``pred`` (the velocity form and the terms' sum at q0); ``G_x``,
    ``G_z``, ``K_x``, ``K_z``, ``K_o``; ``offset_joints``; ``every`` (steps per segment, 0:
    one law for the run); ``schedule`` (the distinct :class:`Segment` s); ``KzZ`` and
    ``GzZ`` (the reference's parts of every step); ``offset`` (an angle term is on)."""

    def __init__(self, lm: LinearModel, reference: ReferenceModel, config, terms: list, banded: bool = False):
        self.lm, self.config, self.terms = lm, config, list(terms)
        self.vf = VelocityForm(lm)
        self.pred = pred = Prediction(self.vf, config, terms=self.terms)
        self.nU = lm.n_in * config.Nc
        self.reference = reference
        self.G_z = self._G_z(pred, self.vf, reference, config)  # g = -(G_z z - G_x x)
        self.G_x = pred.HxF  # the terms' sum: Phi' W_y F (+ the passive terms')
        Hinv = np.linalg.inv(pred.H)
        self.K_z = Hinv @ self.G_z  # unconstrained optimum dU* = K_z z - K_x x
        self.K_x = Hinv @ self.G_x
        #   dU*(k) = K_z z(k) - K_x x(k);   g(k) = (G_x x(k) - G_z z(k)) / scale
        self.neg_K_x = np.ascontiguousarray(-self.K_x)
        self.KzZ = np.ascontiguousarray(reference.Z @ self.K_z.T)
        self.GzZ = -(reference.Z @ self.G_z.T)
        # an angle term's offset o(k) = q(k)[offset_joints] - o_ref: dU* gets -K_o o(k)
        self.offset = any(t.offset for t in self.terms)
        self.K_o = Hinv @ pred.G_o  # the optimum's gain on o(k) (no column without an angle term)
        self.offset_joints = pred.offset_joints
        self.rest_weighted = any(t.scheduled for t in self.terms)
        self.every = config.relinearize_every
        if self.rest_weighted and not self.every:
            self.every = 1  # the rest weight's gains change every step; the model stays at q0
        self.schedule: list[Segment] = []
        self.q_final = None  # the arm's balance at the plan's final output (a scheduled law)
        if self.every:
            if banded:
                raise ConfigError("mpc.relinearize_every and mpc.passive_rest_weight are not supported with "
                                  "bench2's output band; set them to 0")
            self.GzZ = self._tabulate(reference, config)
        if self.offset and banded:
            raise ConfigError("mpc.passive_angle_weight and mpc.passive_rest_angle_weight are not supported "
                              "with bench2's output band; set them to 0")
        if not self.schedule:  # one law: the offset's tables hold one segment
            self.seg_list = [0]
            self.neg_K_o_views = (np.ascontiguousarray(-self.K_o),)
            self.G_o_views = (np.ascontiguousarray(pred.G_o),)
            self.o_ref_views = (np.ascontiguousarray(pred.offset_ref),)

    @staticmethod
    def _G_z(pred: Prediction, vf: VelocityForm, reference: ReferenceModel, config) -> np.ndarray:
        """The gradient's gain on z: G_r N (G_r = Phi' W_y, the paper's), or with
        ``mpc.feedforward = "regulator"`` and a reference model that has dynamics,
        G_x Pi + H P (:func:`regulator_plan`; see ``MPCConfig.feedforward``)."""
        G_z = pred.G_r @ reference.N
        mode = getattr(config, "feedforward", "none")
        model = reference.dynamics() if mode != "none" else None
        if model is None:
            return G_z
        Pi, _Gamma, P = regulator_plan(vf, model[0], model[1], config.Nc, getattr(config, "move_steps", 1),
                                        Z=reference.Z)
        # every term measured from the reference's own motion x = Pi z, dU = P z (the tip's
        # target F Pi z + Phi P z, R's dU - P z, the passive speeds' along it), so
        # G_z = G_x Pi + H P and the optimum is dU* = P z - K_x (x - Pi z)
        return pred.HxF @ Pi + pred.H @ P

    def _tabulate(self, reference: ReferenceModel, config) -> np.ndarray:
        """Gains of every segment of ``every`` steps (see MPCConfig); fills the per-step
        feedforward table and returns the QP's per-step -G_z z(k) (unscaled)."""
        every, Np, lm = self.every, config.Np, self.lm
        robot = lm.robot
        relin = config.relinearize_every > 0
        n_seg = reference.n_steps // every + 1
        by_target: dict = {}
        seg_of: list = []
        q = lm.q0
        start = rest_start(reference) if self.rest_weighted else None
        # the arm's static balance at the plan's final pose (the model's arm)
        self.q_final = robot.pose_for_output(reference.r[-1], lm.q0)
        for j in range(n_seg):
            target = reference.r[min(j * every + Np // 2, reference.r.shape[0] - 1)] if relin else lm.y0
            # the segment's first step k = j * every: horizon row i predicts step k + i + 1
            rest_from = None if start is None else int(np.clip(start - j * every - 1, 0, Np))
            key = (tuple(np.round(np.atleast_1d(target), 12)), rest_from)
            if key not in by_target:
                if relin:
                    q = robot.pose_for_output(target, q)
                    lm_j = linearize(robot, q, lm.ts)
                else:
                    lm_j = lm
                vf_j = VelocityForm(lm_j)
                pred_j = Prediction(vf_j, config, rest_from, terms=self.terms, q_lin=lm_j.q0,
                                    q_final=self.q_final)
                G_z = self._G_z(pred_j, vf_j, reference, config)
                Hinv = np.linalg.inv(pred_j.H)
                by_target[key] = len(self.schedule)
                self.schedule.append(Segment(lm_j, Hinv @ pred_j.HxF, Hinv @ G_z, pred_j.H, pred_j.HxF, G_z,
                                             Hinv @ pred_j.G_o, pred_j.G_o, pred_j.offset_ref))
            seg_of.append(by_target[key])
        self.seg_of = np.array(seg_of)
        self.neg_K_x_tab = np.ascontiguousarray(np.stack([-s.K_x for s in self.schedule]))
        # fixed views and a plain list, so a step picks its gains without allocating
        self.neg_K_x_views = tuple(self.neg_K_x_tab[i] for i in range(len(self.schedule)))
        self.seg_list = [int(i) for i in seg_of]
        self.neg_K_o_views = tuple(np.ascontiguousarray(-s.K_o) for s in self.schedule)
        self.G_o_views = tuple(np.ascontiguousarray(s.G_o) for s in self.schedule)
        self.o_ref_views = tuple(np.ascontiguousarray(s.o_ref) for s in self.schedule)
        GzZ = np.empty((reference.Z.shape[0], self.nU))
        for j, i in enumerate(seg_of):  # the reference's part, per step, with its segment's gains
            rows = slice(j * every, min((j + 1) * every, reference.Z.shape[0]))
            seg = self.schedule[i]
            self.KzZ[rows] = reference.Z[rows] @ seg.K_z.T
            GzZ[rows] = -(reference.Z[rows] @ seg.G_z.T)
        return GzZ

    def linear_feedback(self, u_max: np.ndarray, estimator=None) -> LinearFeedback:
        """The law with the input box inactive (:mod:`mbctl.feedback`): the gains at the
        model's q0, and those of every distinct segment of a schedule."""
        joints = tuple(self.offset_joints.tolist())
        frozen = tuple(Gains(s.lm, s.K_x, s.K_o, joints) for s in self.schedule)
        return LinearFeedback(Gains(self.lm, self.K_x, self.K_o, joints), u_max=u_max, estimator=estimator,
                              Np=self.config.Np, frozen=frozen)
