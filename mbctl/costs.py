"""Stage 4: the MPC's cost as a sum of terms, each one class (eq. 7 and beyond the paper).

A term is a quadratic penalty over the horizon on a linear map of the prediction:

    e = F_e x(k) + Phi_e dU + T_e o(k)        J_e = e' W_e e        (W_e diagonal)

x(k) is the velocity-form state, dU the Nc moves and o(k) = q(k)[joints] - q_ref an
optional offset of some joint angles from a reference pose (the angle q(k+i) is q(k) plus
the predicted increments, so an angle term needs the measured angle itself). Expanded in
dU, a term contributes

    H   += Phi_e' W_e Phi_e     the Hessian block                     (:attr:`Block.H`)
    G_x += Phi_e' W_e F_e       the gradient's gain on the state x(k)  (:attr:`Block.G_x`)
    G_o  = Phi_e' W_e T_e       the gradient's gain on the offset o(k) (:attr:`Block.G_o`)

The tip-tracking term (eq. 6-7) has the reference too: e = F x + Phi dU - r_J, so
g gets -G_r r_J = -G_r N z with G_r = Phi' W_y (:attr:`Block.G_r`). The QP in dU is then

    min 1/2 dU' H dU + g' dU,   g = G_x x(k) - G_z z(k) + G_o o(k),   G_z = G_r N

and its unconstrained minimiser dU* = K_z z - K_x x - K_o o, with K = H^-1 G.

:class:`Prediction` sums a list of terms; the controller (:mod:`mbctl.mpc`), the QP
(:mod:`mbctl.qp`, which takes the summed H and G_x, and G_o o(k) as ``extra_g``) and the
closed-loop analysis (:mod:`mbctl.analysis`, through the controller's
:class:`mbctl.feedback.LinearFeedback`) use only the sums. A term whose weights depend on
the step (the plan's final rest coming into the horizon) says so (``scheduled``): the
controller then tabulates the gains of every step before the run.

Built-in terms and their ``[mpc]`` keys: :class:`TipTracking` (Q, S), :class:`InputIncrement`
(R), :class:`PassiveDamping` (passive_weight), :class:`PassiveRestSpeed`
(passive_rest_weight), :class:`PassiveRestAngle` (passive_rest_angle_weight),
:class:`PassiveAngle` (passive_angle_weight).

A plugin adds a term through the entry-point group ``mbctl.costs``: a class decorated with
``@register_cost("name", section="name", config=Dataclass)``, whose ``from_config(cfg)``
returns the term, or None when it is off. Its section is a study section like any other
(keys and types from the dataclass, see :mod:`mbctl.schema`). ``examples/cost_plugin/`` is a
complete one (a tip-speed penalty).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mbctl._util import Registry
from mbctl.errors import ConfigError, RegistryError
from mbctl.velocity import VelocityForm, predict_rows


def channel_weights(value, size: int, name: str) -> np.ndarray:
    """A number, or one value per channel, as ``size`` values (``name`` for the message)."""
    w = np.atleast_1d(np.asarray(value, float))
    if w.size == 1:
        w = np.repeat(w, size)
    if w.size != size:
        expected = "1" if size == 1 else f"1 or {size}"
        raise ConfigError(f"mpc.{name} has {w.size} values; expected {expected} (one per channel)")
    return w


class Horizon:
    """What a term sees of one segment of the run: the velocity form ``vf``, Np, Nc,
    move_steps (the samples each move is held, ``MPCConfig.move_steps``), and

    rest_from: the first horizon row (0-based; row i predicts step k + i + 1) that falls in
        the plan's final rest, None when no row of this segment does;
    q_lin: the segment's linearisation pose [rad] (the model's q0);
    q_final: the arm's static balance at the plan's final output (None: not known here).

    The prediction rows that several terms share are built once per segment."""

    def __init__(self, vf: VelocityForm, Np: int, Nc: int, rest_from: int | None = None,
                 q_lin: np.ndarray | None = None, q_final: np.ndarray | None = None, move_steps: int = 1):
        self.vf, self.Np, self.Nc, self.rest_from = vf, Np, Nc, rest_from
        self.move_steps = move_steps
        self.q_lin, self.q_final = q_lin, q_final
        self.passive = list(vf.passive)
        self.n_p = len(self.passive)
        self.nU = vf.B.shape[1] * Nc

    def rows(self, C: np.ndarray):
        """(F, Phi) of the output map C of the state, rows stacked by time (i = 1 .. Np)."""
        return predict_rows(self.vf.A, self.vf.B, C, self.Np, self.Nc, self.move_steps,
                            cache=getattr(self.vf, "rows_cache", None))

    @cached_property
    def tip(self):
        """(F, Phi) of the tip outputs y(k+i) (eq. 6)."""
        return self.rows(self.vf.C)

    @cached_property
    def passive_speed(self):
        """(F_p, Phi_p) of the passive speeds dq_p(k+i) / Ts (the velocity-form increments)."""
        vf, n_p = self.vf, self.n_p
        E = np.zeros((n_p, vf.A.shape[0]))
        E[np.arange(n_p), self.passive] = 1.0 / vf.ts
        return self.rows(E)

    @cached_property
    def passive_angle(self):
        """(F_q, Phi_q) of the passive angles' predicted change q_p(k+i) - q_p(k): the
        running sums of the predicted increments."""
        vf, n_p, Np = self.vf, self.n_p, self.Np
        E = np.zeros((n_p, vf.A.shape[0]))
        E[np.arange(n_p), self.passive] = 1.0
        F_e, Phi_e = self.rows(E)
        F_q = np.cumsum(F_e.reshape(Np, n_p, -1), axis=0).reshape(Np * n_p, -1)
        Phi_q = np.cumsum(Phi_e.reshape(Np, n_p, -1), axis=0).reshape(Np * n_p, -1)
        return F_q, Phi_q

    def rest_rows(self, per_row: np.ndarray, size: int) -> np.ndarray | None:
        """A weight vector over the horizon's rows (``size`` values a row) that holds
        ``per_row`` on the rows at rest and 0 before, or None when no row is at rest."""
        if self.rest_from is None or self.rest_from >= self.Np:
            return None
        start = max(self.rest_from, 0)
        W = np.zeros(size * self.Np)
        W[start * size:] = np.tile(per_row, self.Np - start)
        return W


@dataclass(frozen=True)
class Block:
    """One term's part of the QP over a segment (see the module docstring).

    H: (nU, nU) or None (no Hessian part); G_x: (nU, n_aug) or None; G_o: (nU, len(joints))
    or None; G_r: (nU, n_out Np), the tip term's gain on r_J, or None. rows: the term's
    (F_e, Phi_e, W_e) for inspection and tests."""

    H: np.ndarray | None = None
    G_x: np.ndarray | None = None
    G_o: np.ndarray | None = None
    G_r: np.ndarray | None = None
    rows: tuple = ()


def quadratic(F: np.ndarray | None, Phi: np.ndarray, W: np.ndarray, T: np.ndarray | None = None) -> Block:
    """The block of e = F x + Phi dU (+ T o) weighted by diag(W)."""
    return Block(
        H=Phi.T @ (W[:, None] * Phi),
        G_x=None if F is None else Phi.T @ (W[:, None] * F),
        G_o=None if T is None else Phi.T @ (W[:, None] * T),
        rows=(F, Phi, W),
    )


class CostTerm:
    """One term of the cost. Subclasses set ``key`` (its config key, or its plugin's name)
    and implement :meth:`block`; an angle term sets ``offset = True`` and implements
    :meth:`offset_ref`. ``scheduled``: its weights change along the plan (the controller
    tabulates every step's gains)."""

    key: str = ""
    scheduled: bool = False
    offset: bool = False

    def block(self, h: Horizon) -> Block | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def offset_ref(self, h: Horizon) -> tuple[list[int], np.ndarray]:
        """(joints, q_ref): the offset o(k) = q(k)[joints] - q_ref of an angle term."""
        raise NotImplementedError  # pragma: no cover

    def _need_passive(self, h: Horizon, value) -> None:
        if h.n_p == 0:
            raise ConfigError(f"mpc.{self.key} = {value}; the arm has no passive joint")


class TipTracking(CostTerm):
    """eq. 6-7: (r_J - Y)' W_y (r_J - Y), W_y = diag(Q .. Q, S) [1/m^2]."""

    key = "Q"

    def __init__(self, Q, S):
        self.Q, self.S = Q, S

    def block(self, h):
        F, Phi = h.tip
        n_out = h.vf.C.shape[0]
        Wy = np.concatenate([np.tile(channel_weights(self.Q, n_out, "Q"), h.Np - 1),
                             channel_weights(self.S, n_out, "S")])
        PhiT_Wy = Phi.T * Wy
        return Block(H=Phi.T @ (Wy[:, None] * Phi), G_x=Phi.T @ (Wy[:, None] * F), G_r=PhiT_Wy, rows=(F, Phi, Wy))


class InputIncrement(CostTerm):
    """eq. 7: dU' W_du dU, W_du = diag(R .. R) [1/(N m)^2]."""

    key = "R"

    def __init__(self, R):
        self.R = R

    def block(self, h):
        Wdu = np.tile(channel_weights(self.R, h.vf.B.shape[1], "R"), h.Nc)
        return Block(H=np.diag(Wdu), rows=(None, None, Wdu))


class PassiveDamping(CostTerm):
    """``[mpc] passive_weight``: the passive joints' predicted speeds dq_p(k+i) / Ts over
    the whole horizon, zero reference [1/(rad/s)^2]: damps the modes the tip hardly sees."""

    key = "passive_weight"

    def __init__(self, weight):
        self.weight = weight

    def block(self, h):
        self._need_passive(h, self.weight)
        F_p, Phi_p = h.passive_speed
        return quadratic(F_p, Phi_p, np.tile(channel_weights(self.weight, h.n_p, self.key), h.Np))


class PassiveRestSpeed(CostTerm):
    """``[mpc] passive_rest_weight``: the same passive speeds, on the predicted steps in the
    plan's final rest only [1/(rad/s)^2]: arrive at rest with the passive joints still."""

    key = "passive_rest_weight"
    scheduled = True

    def __init__(self, weight):
        self.weight = weight

    def block(self, h):
        self._need_passive(h, self.weight)
        W = h.rest_rows(channel_weights(self.weight, h.n_p, self.key), h.n_p)
        if W is None:
            return None
        F_p, Phi_p = h.passive_speed
        return quadratic(F_p, Phi_p, W)


class PassiveRestAngle(CostTerm):
    """``[mpc] passive_rest_angle_weight``: the passive angles q_p(k+i) about their static
    balance at the plan's final pose, on the predicted steps in the final rest [1/rad^2].
    q_p(k+i) = q_p(k) + the predicted increments, so the optimum gets -K_o (q_p(k) - q_rest)."""

    key = "passive_rest_angle_weight"
    scheduled = True
    offset = True

    def __init__(self, weight):
        self.weight = weight

    def offset_ref(self, h):
        pose = h.q_final if h.q_final is not None else h.q_lin
        return h.passive, np.asarray(pose, float)[h.passive]

    def block(self, h):
        self._need_passive(h, self.weight)
        W = h.rest_rows(channel_weights(self.weight, h.n_p, self.key), h.n_p)
        if W is None:
            return None
        F_q, Phi_q = h.passive_angle
        return quadratic(F_q, Phi_q, W, np.tile(np.eye(h.n_p), (h.Np, 1)))


class PassiveAngle(CostTerm):
    """``[mpc] passive_angle_weight``: the passive angles q_p(k+i) over the whole horizon
    (rows i = 1 .. Np) about the linearisation pose's passive angles (the segment's pose
    when the model is relinearised) [1/rad^2]: a regulation term on the passive state, as
    LQR's for balancing an upright acrobot or cart-pole. The optimum gets
    -K_o (q_p(k) - q_p,lin)."""

    key = "passive_angle_weight"
    offset = True

    def __init__(self, weight):
        self.weight = weight

    def offset_ref(self, h):
        return h.passive, np.asarray(h.q_lin, float)[h.passive]

    def block(self, h):
        self._need_passive(h, self.weight)
        F_q, Phi_q = h.passive_angle
        W = np.tile(channel_weights(self.weight, h.n_p, self.key), h.Np)
        return quadratic(F_q, Phi_q, W, np.tile(np.eye(h.n_p), (h.Np, 1)))


# the [mpc] terms beyond the paper's two, in the order their blocks are summed
MPC_TERMS = (PassiveDamping, PassiveRestSpeed, PassiveRestAngle, PassiveAngle)


# ------------------------------------------------------------------------- plugins
@dataclass(frozen=True)
class CostEntry:
    """A registered plugin term: ``cls.from_config(cfg)`` -> a CostTerm or None (off);
    ``section``/``config``: its study section and the section's frozen dataclass."""

    name: str
    cls: type
    section: str
    config: type
    summary: str = ""


COSTS = Registry("cost term", "mbctl.costs")


def register_cost(name: str, *, section: str | None = None, config: type, summary: str = ""):
    """Register a plugin cost term class under ``name``, with its study section (default
    ``name``) and config dataclass; a duplicate name or section is an error."""
    section = section or name

    def deco(cls):
        if section in _CORE_SECTIONS:
            raise RegistryError(f"cost term {name!r} claims the core study section [{section}]")
        for other in COSTS.table.values():
            if other.section == section:
                raise RegistryError(f"cost terms {other.name!r} and {name!r} both claim the section [{section}]")
        if not getattr(cls, "key", ""):
            cls.key = name
        COSTS.add(name, CostEntry(name, cls, section, config, summary or (cls.__doc__ or "").strip()))
        return cls

    return deco


_CORE_SECTIONS = {"study", "reference", "mpc", "estimator", "plant", "sensors", "record"}


def cost_sections() -> dict[str, type]:
    """Section name -> config dataclass of every plugin cost term."""
    return {e.section: e.config for _, e in COSTS.items()}


def _on(value) -> bool:
    return bool(np.any(np.asarray(value, float) > 0))


def cost_terms(mpc, sections: dict | None = None) -> list[CostTerm]:
    """The terms of a study: the tip tracking and dU terms, the [mpc] terms that are on
    (a weight > 0), then every plugin term that is on, by name. sections: section name ->
    resolved config (a plugin term's section not given takes its defaults)."""
    terms: list[CostTerm] = [TipTracking(mpc.Q, mpc.S), InputIncrement(mpc.R)]
    terms += [cls(getattr(mpc, cls.key)) for cls in MPC_TERMS if _on(getattr(mpc, cls.key))]
    sections = sections or {}
    for name, entry in sorted(COSTS.items()):
        cfg = sections.get(entry.section)
        term = entry.cls.from_config(cfg if cfg is not None else entry.config())
        if term is not None:
            terms.append(term)
    return terms


class Prediction:
    """eq. 6-7 and beyond: the sum of the cost terms over one segment of Np steps, Nc moves.

    terms: the :class:`CostTerm` list (default: those of ``config``, an
    :class:`mbctl.mpc.MPCConfig`, without plugins); rest_from, q_lin, q_final: see
    :class:`Horizon` (q_lin defaults to the velocity form's q0).

    H = the sum of the terms' Hessian blocks; HxF = G_x, the state's gradient gain; G_r:
    the tip's gain on r_J; G_o: the offsets' gains, one column block per angle term, with
    ``offset_joints`` and ``offset_ref`` (o = q[offset_joints] - offset_ref). F, Phi, Wy,
    Wdu: the tip's rows and the paper's weights (the output band and the recording use
    them). blocks: term key -> its :class:`Block` (None for a term off in this segment)."""

    def __init__(self, vf: VelocityForm, config, rest_from: int | None = None, terms: list | None = None,
                 q_lin: np.ndarray | None = None, q_final: np.ndarray | None = None):
        terms = cost_terms(config) if terms is None else terms
        h = Horizon(vf, config.Np, config.Nc, rest_from, vf.q0 if q_lin is None else q_lin, q_final,
                    getattr(config, "move_steps", 1))
        H = G_x = G_r = None
        blocks, G_o, joints, refs = {}, [], [], []
        for term in terms:
            b = term.block(h)
            blocks[term.key] = b
            if term.offset:
                j, ref = term.offset_ref(h)
                joints += list(j)
                refs.append(np.asarray(ref, float))
                G_o.append(b.G_o if b is not None else np.zeros((h.nU, len(j))))
            if b is None:
                continue
            if b.H is not None:
                H = b.H if H is None else H + b.H
            if b.G_x is not None:
                G_x = b.G_x if G_x is None else G_x + b.G_x
            if b.G_r is not None:
                G_r = b.G_r if G_r is None else G_r + b.G_r
        tip = blocks.get(TipTracking.key)
        if tip is None or H is None:
            raise ConfigError("the MPC cost needs the tip-tracking and input-increment terms")
        dU = blocks.get(InputIncrement.key)
        self.terms, self.blocks = list(terms), blocks
        self.H = H
        self.HxF = G_x if G_x is not None else np.zeros((h.nU, vf.n_aug))
        self.G_r = G_r
        self.F, self.Phi, self.Wy = tip.rows
        self.Wdu = dU.rows[2] if dU is not None else np.zeros(h.nU)
        self.G_o = np.hstack(G_o) if G_o else np.zeros((h.nU, 0))
        self.offset_joints = np.array(joints, dtype=np.intp)
        self.offset_ref = np.concatenate(refs) if refs else np.zeros(0)

    @property
    def scheduled(self) -> bool:
        """Whether a term's weights change along the plan (gains tabulated per step)."""
        return any(t.scheduled for t in self.terms)

    def rows(self, key: str):
        """(F_e, Phi_e, W_e) of the term ``key`` in this segment, or None when it is off."""
        b = self.blocks.get(key)
        return None if b is None else b.rows
