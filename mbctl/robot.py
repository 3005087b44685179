"""Stage 1 of the pipeline: URDF + actuation sidecar -> Pinocchio model (paper eq. 1).

    M(q) q'' + D q' + K (q - q_rest) + d(q, q') + g(q) = P u

Pinocchio gives M (with the rotor inertia as ``model.armature``), d and g for any serial
chain. The URDF cannot say which joints are driven, what springs and viscous damping act
on them, or which frame axis is the controlled output; a TOML *sidecar* next to the URDF
(``arm.urdf`` -> ``arm.toml``) says that. See ``robots/twolink.toml`` for the format.

The sidecar (:mod:`mbctl.sidecar`), the file lookup (:mod:`mbctl.sources`), the loading and
its checks (:mod:`mbctl.robot_loading`) and the statics (:mod:`mbctl.statics`) live in their
own modules; their names are re-exported here, so ``from mbctl.robot import Robot, Sidecar,
resolve_urdf`` keeps working.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl import robot_loading, statics
from mbctl.errors import RobotError
from mbctl.sidecar import (  # noqa: F401  (re-exported)
    AXES,
    DEFAULTS_SCHEMA,
    FRAME_SCHEMA,
    JOINT_SCHEMA,
    LINEARIZATION_SCHEMA,
    OUTPUT_SCHEMA,
    SIDECAR_SCHEMA,
    JointSpec,
    OutputSpec,
    Sidecar,
)
from mbctl.sources import (  # noqa: F401  (re-exported)
    EXAMPLE_ROBOT_DATA_PREFIX,
    _quiet_stderr,
    default_sidecar_path,
    example_robot_data_dir,
    is_sdf,
    resolve_urdf,
    urdf_error,
)
from mbctl.robot_loading import UNITS, joint_kind  # noqa: F401  (re-exported)



# Where the URDF gives no limit (or zero limits), a joint has diverged when it is more than
# this far from its rest position [rad or m] or runs faster than this [rad/s or m/s].
UNLIMITED_TRAVEL = 4 * np.pi
UNLIMITED_SPEED = 1e3


@dataclass
class Robot:
    """A serial chain with actuated and passive (spring-loaded) 1-DoF joints.

    Coordinates q follow Pinocchio's joint order. ``P`` maps the n_in actuator torques to
    the n generalised forces. The controlled outputs are n_out = n_in frame axes.
    """

    urdf_path: Path
    sidecar: Sidecar
    model: object = field(repr=False)
    joint_names: tuple[str, ...]
    P: np.ndarray
    K: np.ndarray
    D: np.ndarray
    q_rest: np.ndarray
    effort_limit: np.ndarray
    output_frame_ids: tuple[int, ...]
    output_axes: tuple[int, ...]
    # joint -> {value: "urdf" | "sidecar"}: where the damping and effort limit came from
    sources: dict = field(default_factory=dict)
    # What loading decided that the files do not say outright (joints locked by default,
    # continuous joints read as revolute): one line each, for the user to see.
    notes: tuple[str, ...] = ()
    # "revolute" or "prismatic" per coordinate (see UNITS)
    joint_kinds: tuple[str, ...] = ()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        urdf: str | Path,
        sidecar: str | Path | None = None,
        *,
        payload_delta: float = 0.0,
        payload_scale: float = 1.0,
        stiffness_scale: float = 1.0,
        urdf_text: str | None = None,
        sidecar_text: str | None = None,
    ) -> "Robot":
        """Load ``urdf`` and its sidecar (default: same name, ``.toml``); the loading and its
        checks are :func:`mbctl.robot_loading.load`.

        urdf_text, sidecar_text: the contents of the files, read elsewhere (a sweep ships
            them to workers that do not share the file system); ``urdf`` and ``sidecar``
            then only name them in messages and nothing is read from disk.

        payload_delta: extra point mass [kg] on the first output frame (model mismatch).
        payload_scale: factor on the URDF mass of the first output frame's link (the
            payload), applied as a point mass at that frame (model mismatch).
        stiffness_scale: factor on every spring stiffness (model mismatch), > 0.
        """
        return robot_loading.load(cls, urdf, sidecar, payload_delta=payload_delta, payload_scale=payload_scale,
                                  stiffness_scale=stiffness_scale, urdf_text=urdf_text, sidecar_text=sidecar_text)

    # ------------------------------------------------------------------ sizes
    def __post_init__(self):
        # (j, frame id, axis) of each output, for the per-step forward kinematics
        # grouped by frame, so that a frame with several output axes is placed once:
        # ((frame id, ((j, axis), ...)), ...)
        frames: dict = {}
        for j, (f, a) in enumerate(zip(self.output_frame_ids, self.output_axes)):
            frames.setdefault(int(f), []).append((j, int(a)))
        self._output_frames = tuple((f, tuple(pairs)) for f, pairs in frames.items())

    @property
    def n(self) -> int:
        return self.model.nv

    @property
    def n_in(self) -> int:
        return self.P.shape[1]

    @property
    def n_out(self) -> int:
        return len(self.output_frame_ids)

    @property
    def actuated(self) -> np.ndarray:
        """Indices of the actuated coordinates."""
        return np.flatnonzero(self.P.sum(axis=1))

    @property
    def passive(self) -> np.ndarray:
        """Indices of the passive coordinates."""
        return np.flatnonzero(self.P.sum(axis=1) == 0)

    def unit(self, i: int, quantity: str) -> str:
        """The unit of ``quantity`` (a key of UNITS: q, v, effort, stiffness, damping,
        armature) for coordinate ``i``: rad and N m for a revolute joint, m and N for a
        prismatic one."""
        return UNITS[self.joint_kinds[i] if self.joint_kinds else "revolute"][quantity]

    @property
    def output_labels(self) -> tuple[str, ...]:
        return tuple(o.label for o in self.sidecar.outputs)

    def new_data(self):
        return self.model.createData()

    def default_q0(self) -> np.ndarray:
        if self.sidecar.q0 is not None:
            q0 = np.array(self.sidecar.q0)
            if q0.shape != (self.n,):
                raise RobotError(
                    f"{self.sidecar.path}: linearization.q0 has {q0.size} values; "
                    f"expected {self.n} ({', '.join(self.joint_names)})"
                )
            return q0
        # derived: the springs' rest; an actuated joint whose rest lies outside its limits
        # starts at the middle of them (its motor holds it there; the plant refuses a pose
        # outside the limits). A passive joint's rest is inside them (checked at load).
        q0 = self.q_rest.copy()
        lo, hi = self.position_limits()
        free = np.zeros(self.n, bool)
        free[self.actuated] = True
        free &= (q0 < lo) | (q0 > hi)
        q0[free] = 0.5 * (lo[free] + hi[free])
        return q0

    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The joints' position limits [rad or m] (lower, upper), as the plant enforces
        them: the URDF's, or for a joint without (lower = upper, as URDFs write "no
        limit") the spring rest +- UNLIMITED_TRAVEL."""
        lo = np.array(self.model.lowerPositionLimit, float)
        hi = np.array(self.model.upperPositionLimit, float)
        unset = ~(lo < hi) | ~np.isfinite(lo) | ~np.isfinite(hi)
        lo[unset] = self.q_rest[unset] - UNLIMITED_TRAVEL
        hi[unset] = self.q_rest[unset] + UNLIMITED_TRAVEL
        return lo, hi

    # ------------------------------------------------------------------ dynamics (eq. 1)
    def mass_matrix(self, q, data=None) -> np.ndarray:
        """M(q) [kg m^2], rotor inertia included (CRBA)."""
        import pinocchio as pin

        data = data or self.new_data()
        M = pin.crba(self.model, data, np.asarray(q, float))
        return np.triu(M) + np.triu(M, 1).T

    def nonlinear_effects(self, q, v, data=None) -> np.ndarray:
        """d(q, q') + g(q) [N m]."""
        import pinocchio as pin

        data = data or self.new_data()
        return pin.nonLinearEffects(self.model, data, np.asarray(q, float), np.asarray(v, float)).copy()

    def gravity(self, q, data=None) -> np.ndarray:
        """g(q) [N m]."""
        import pinocchio as pin

        data = data or self.new_data()
        return pin.computeGeneralizedGravity(self.model, data, np.asarray(q, float)).copy()

    def spring_damper_torque(self, q, v) -> np.ndarray:
        """-K (q - q_rest) - D q' [N m]: the passive joint forces."""
        return -self.K @ (np.asarray(q) - self.q_rest) - self.D @ np.asarray(v)

    def forward_dynamics(self, q, v, u, data=None) -> np.ndarray:
        """q'' from ABA with the springs, damping and armature [rad/s^2]."""
        import pinocchio as pin

        data = data or self.new_data()
        tau = self.P @ np.asarray(u, float) + self.spring_damper_torque(q, v)
        return pin.aba(self.model, data, np.asarray(q, float), np.asarray(v, float), tau).copy()

    # ------------------------------------------------------------------ kinematics
    def outputs(self, q, data=None, out: np.ndarray | None = None) -> np.ndarray:
        """The controlled outputs y(q) [m]: world coordinates of the output frames.

        Only the output frames are placed (not every frame); ``out`` receives the result
        without allocation (the control loop binds :meth:`output_writer` once instead)."""
        if data is None:
            data = self.new_data()
        if out is None:
            out = np.empty(self.n_out)
        self.output_writer(data, out)(q if isinstance(q, np.ndarray) else np.asarray(q, float))
        return out

    def output_writer(self, data, out: np.ndarray):
        """``write(q)``: :meth:`outputs` of the angles ``q`` (an array) into ``out``, with
        the Pinocchio calls and the frames bound once (the control loop's per-step call);
        the same numbers."""
        import pinocchio as pin

        model, fk, place = self.model, pin.forwardKinematics, pin.updateFramePlacement
        frames = self._output_frames
        if len(frames) == 1 and len(frames[0][1]) == 1:  # one output axis: no loops
            f, ((j, a),) = frames[0]

            def write(q):
                fk(model, data, q)
                out[j] = place(model, data, f).translation[a]
        else:
            def write(q):
                fk(model, data, q)
                for f, pairs in frames:
                    t = place(model, data, f).translation
                    for j, a in pairs:
                        out[j] = t[a]
        return write

    def outputs_along(self, Q: np.ndarray) -> np.ndarray:
        """y(q) for every row of ``Q`` (steps x n) [m]: :meth:`outputs`, row by row."""
        out = np.empty((Q.shape[0], self.n_out))
        y = np.empty(self.n_out)
        write = self.output_writer(self.new_data(), y)
        for q, row in zip(np.asarray(Q, float), out):
            write(q)
            row[:] = y
        return out

    def frame_positions(self, Q: np.ndarray, frame_id: int) -> np.ndarray:
        """World position [m] of one frame for every row of ``Q`` (steps x 3)."""
        import pinocchio as pin

        data = self.new_data()
        out = np.empty((Q.shape[0], 3))
        for k, q in enumerate(Q):
            pin.forwardKinematics(self.model, data, q)
            out[k] = pin.updateFramePlacement(self.model, data, frame_id).translation
        return out

    def output_jacobian(self, q, data=None) -> np.ndarray:
        """dy/dq (n_out x n), rows of the world-aligned frame Jacobians."""
        import pinocchio as pin

        data = data or self.new_data()
        q = np.asarray(q, float)
        pin.computeJointJacobians(self.model, data, q)
        pin.updateFramePlacements(self.model, data)
        rows = []
        for f, a in zip(self.output_frame_ids, self.output_axes):
            J = pin.getFrameJacobian(self.model, data, f, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            rows.append(np.asarray(J).reshape(6, self.model.nv)[a])  # (6,) for a one-joint arm
        return np.array(rows).reshape(len(rows), self.model.nv)

    # ------------------------------------------------------------------ statics (mbctl.statics)
    def static_residual(self, q, data=None) -> tuple[np.ndarray, np.ndarray]:
        """(u0, r): see :func:`mbctl.statics.static_residual`."""
        return statics.static_residual(self, q, data)

    def find_equilibrium(self, q, *, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
        """Passive coordinates in static balance: see :func:`mbctl.statics.find_equilibrium`."""
        return statics.find_equilibrium(self, q, tol=tol, max_iter=max_iter)

    def pose_for_output(self, y, q_guess=None, *, tol: float = 1e-12, max_iter: int = 100):
        """A static pose with outputs ``y`` [m]: see :func:`mbctl.statics.pose_for_output`."""
        return statics.pose_for_output(self, y, q_guess, tol=tol, max_iter=max_iter)
