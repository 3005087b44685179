"""A second engine as the plant: MuJoCo (``[plant] engine = "mujoco"``, the optional extra
``mbctl[mujoco]``). The controllers keep Pinocchio's model; only the simulated arm changes.

The arm is compiled into MuJoCo from the same files: MuJoCo's own URDF parser reads the
links, joints and inertias (``mujoco.MjSpec.from_string``), and the sidecar's facts are
written onto the joints of the spec: ``stiffness`` and ``springref`` (the spring and its
rest angle), ``damping``, ``armature`` (rotor inertia); each actuated joint gets a motor
(gear 1, ``ctrlrange`` the effort limit) whose first-order ``filter`` dynamics is the
actuator lag (plant.actuator_tau). The plant's payload change (plant.payload_scale,
payload_delta) is a point mass on a body welded at the output frame, as Pinocchio's plant
adds it. Contacts, joint limits and geometry are left out (the Pinocchio plant has none
of them); the divergence test is the Pinocchio plant's.

Two modelling differences, both measured (tests/test_plant_mujoco.py):
- MuJoCo requires positive principal inertias. A slender rod's zero inertia about its own
  axis (and a point mass's zero inertia) is raised to INERTIA_FLOOR kg m^2 about that
  axis; with the joints' axes off that axis it changes no motion of the paper's arm.
- MuJoCo integrates the actuator's filter with the mechanics (RK4 here), where the
  Pinocchio plant solves the lag exactly; the substeps are chosen fine enough
  (h <= actuator_tau / LAG_STEPS_PER_TAU) that the difference is below 1e-6.
"""

from __future__ import annotations

import numpy as np

from mbctl.errors import ConfigError
from mbctl.plant import Plant, PlantConfig
from mbctl.sources import _quiet_stderr

INERTIA_FLOOR = 1e-12  # [kg m^2]: the smallest principal inertia given to MuJoCo
LAG_STEPS_PER_TAU = 20  # RK4 substeps per actuator time constant


def require_mujoco():
    """The mujoco module, or a one-line error naming the extra."""
    try:
        import mujoco
    except ImportError:
        raise ConfigError('plant.engine = "mujoco" needs MuJoCo: pip install "mbctl[mujoco]" '
                          "(or pip install mujoco)") from None
    return mujoco


def _urdf_text(robot) -> str:
    text = getattr(robot, "urdf_text", None)
    if text:
        return text
    return robot.urdf_path.read_text()


def _coefficient(current, value: float):
    """A joint's linear coefficient as its spec field takes it: a number, or (MuJoCo 4's
    polynomial springs and dampers) the linear term of a coefficient vector."""
    if np.ndim(current) == 0:
        return float(value)
    out = np.zeros(np.size(current))
    out[0] = float(value)
    return out


def _floor_inertia(body) -> None:
    """Raise non-positive principal inertias of a body to INERTIA_FLOOR (MuJoCo's rule)."""
    full = np.asarray(body.fullinertia, float)
    if np.all(np.isfinite(full)):
        xx, yy, zz, xy, xz, yz = full
        I = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    else:
        I = np.diag(np.asarray(body.inertia, float))
    w, V = np.linalg.eigh(I)
    if np.all(w > 0):
        return
    w = np.maximum(w, INERTIA_FLOOR)
    I = (V * w) @ V.T
    body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]


def _body_inertia(mujoco, body) -> np.ndarray:
    """The body's rotational inertia about its COM in the body frame (3 x 3)."""
    full = np.asarray(body.fullinertia, float)
    if np.all(np.isfinite(full)):
        xx, yy, zz, xy, xz, yz = full
        I = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    else:
        I = np.diag(np.asarray(body.inertia, float))
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(body.iquat, float))
    R = R.reshape(3, 3)
    return R @ I @ R.T


def _add_point_mass(mujoco, body, delta: float, at: np.ndarray) -> None:
    """Add a point mass ``delta`` [kg] (negative too: a lighter payload) at ``at`` in the
    body frame, as Pinocchio's plant adds it: the body's mass, COM and inertia combined."""
    m, c = float(body.mass), np.asarray(body.ipos, float)
    if not np.all(np.isfinite(c)):
        c = np.zeros(3)
    I = _body_inertia(mujoco, body) if m > 0 else np.zeros((3, 3))
    total = m + delta
    if not total > 0:
        raise ConfigError(f"the payload change of {delta:g} kg leaves no mass on body {body.name!r}")
    com = (m * c + delta * at) / total

    def shift(mass, p):
        d = p - com
        return mass * (d @ d * np.eye(3) - np.outer(d, d))

    J = I + shift(m, c) + shift(delta, at)
    w, V = np.linalg.eigh(0.5 * (J + J.T))
    J = (V * np.maximum(w, INERTIA_FLOOR)) @ V.T
    body.mass = total
    body.ipos = com
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.fullinertia = [J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]]
    body.explicitinertial = True


def _lock(mujoco, spec, robot) -> None:
    """Weld the joints Pinocchio's model locks (the sidecar's ``locked = <position>``, 0 for
    a joint it does not name): the child body turned (or moved) by the locked position
    about (along) the joint's axis, and the joint removed."""
    kept = set(robot.joint_names)
    locked = getattr(robot.sidecar, "locked", {}) or {}
    for j in list(spec.joints):
        if j.name in kept:
            continue
        value = float(locked.get(j.name, 0.0))
        body = j.parent
        axis = np.asarray(j.axis, float)
        axis = axis / np.linalg.norm(axis)
        if value != 0.0:
            if j.type == mujoco.mjtJoint.mjJNT_HINGE:
                turn = np.r_[np.cos(value / 2), np.sin(value / 2) * axis]
                quat = np.zeros(4)
                mujoco.mju_mulQuat(quat, np.asarray(body.quat, float), turn)
                body.quat = quat
            elif j.type == mujoco.mjtJoint.mjJNT_SLIDE:
                rot = np.zeros(9)
                mujoco.mju_quat2Mat(rot, np.asarray(body.quat, float))
                body.pos = np.asarray(body.pos, float) + rot.reshape(3, 3) @ (value * axis)
            else:
                raise ConfigError(f"{robot.urdf_path}: cannot lock joint {j.name!r} of MuJoCo type {j.type}")
        spec.delete(j)


def build_model(robot, ts: float, substeps: int, actuator_tau: float, payload_delta: float = 0.0,
                payload_scale: float = 1.0):
    """(MjModel, joint qpos addresses in Pinocchio's joint order, actuator order) of the
    arm ``robot`` (its URDF and sidecar; the payload arguments as in ``Robot.load``),
    integrated by RK4 at ts / substeps."""
    mujoco = require_mujoco()
    # MuJoCo warns of URDF limits it ignores (the plant uses none) on stderr and into a
    # MUJOCO_LOG.TXT in the working directory; a handler of our own keeps both quiet
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        return _build_model(mujoco, robot, ts, substeps, actuator_tau, payload_delta, payload_scale)
    finally:
        mujoco.set_mju_user_warning(previous)


def _build_model(mujoco, robot, ts, substeps, actuator_tau, payload_delta, payload_scale):

    try:
        with _quiet_stderr():  # MuJoCo warns on stderr of URDF limits it ignores (we use none)
            spec = mujoco.MjSpec.from_string(_urdf_text(robot))
    except Exception as exc:  # noqa: BLE001 - MuJoCo's parser raises ValueError by version
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"{robot.urdf_path}: MuJoCo cannot read this URDF ({first})") from None
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    for geom in list(spec.geoms):  # no contacts and no meshes to load: the inertias are the URDF's
        spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for body in spec.bodies:
        if body.name != "world" and body.explicitinertial:
            _floor_inertia(body)
    names = robot.joint_names
    _lock(mujoco, spec, robot)
    joints = {j.name: j for j in spec.joints}
    missing = [n for n in names if n not in joints]
    if missing:
        raise ConfigError(f"{robot.urdf_path}: MuJoCo's model has no joint {missing[0]!r}")
    for i, name in enumerate(names):
        j = joints[name]
        j.stiffness = _coefficient(j.stiffness, robot.K[i, i])
        j.springref = float(robot.q_rest[i])
        j.damping = _coefficient(j.damping, robot.D[i, i])
        j.armature = float(robot.model.armature[i])
        j.frictionloss = 0.0
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    # the payload change: a point mass welded at the first output frame
    delta = payload_delta
    frame = robot.sidecar.outputs[0].frame
    body_names = {b.name: b for b in spec.bodies}
    if frame in body_names:
        parent, offset = body_names[frame], np.zeros(3)
    else:  # a sidecar frame: its parent frame's body and offset
        parent_name, xyz = robot.sidecar.frames.get(frame, (None, (0.0, 0.0, 0.0)))
        if parent_name not in body_names:
            raise ConfigError(f"{robot.urdf_path}: the output frame {frame!r} is no link MuJoCo knows")
        parent, offset = body_names[parent_name], np.asarray(xyz, float)
    if payload_scale != 1.0:
        if not parent.mass > 0 or frame not in body_names:
            raise ConfigError(f"{robot.urdf_path}: payload_scale needs the output frame {frame!r} to be a "
                              "URDF link with a mass")
        delta += (payload_scale - 1.0) * parent.mass
    if delta != 0.0:
        _add_point_mass(mujoco, parent, delta, offset)
    # motors on the actuated joints, the lag as first-order filter dynamics
    for col, i in enumerate(robot.actuated):
        act = spec.add_actuator(name=f"motor_{names[i]}", target=names[i])
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gear = [1.0, 0, 0, 0, 0, 0]
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.gainprm = [1.0] + [0.0] * 9
        act.biastype = mujoco.mjtBias.mjBIAS_NONE
        limit = float(robot.effort_limit[col])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-limit, limit]
        if actuator_tau > 0:
            act.dyntype = mujoco.mjtDyn.mjDYN_FILTER
            act.dynprm = [actuator_tau] + [0.0] * 9
        else:
            act.dyntype = mujoco.mjtDyn.mjDYN_NONE
    spec.option.timestep = ts / substeps
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.gravity = np.asarray(robot.model.gravity.linear, float)
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    try:
        with _quiet_stderr():
            model = spec.compile()
    except Exception as exc:  # noqa: BLE001
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"{robot.urdf_path}: MuJoCo cannot compile this arm ({first})") from None
    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in names], dtype=np.intp)
    dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in names], dtype=np.intp)
    return model, qadr, dadr


def mujoco_substeps(pinocchio_substeps: int, ts: float, actuator_tau: float) -> int:
    """RK4 substeps of the MuJoCo plant: at least the Pinocchio plant's, and fine enough for
    the actuator filter (h <= actuator_tau / LAG_STEPS_PER_TAU)."""
    lag = int(np.ceil(LAG_STEPS_PER_TAU * ts / actuator_tau)) if actuator_tau > 0 else 1
    return max(pinocchio_substeps, lag)


class MujocoPlant(Plant):
    """The nonlinear arm in MuJoCo, with :class:`mbctl.plant.Plant`'s interface: s = [q; v]
    and the applied torque tau after each control period, the same ZOH command clipped to
    the effort limit, and the same divergence test.

    robot: the simulated arm as Pinocchio loads it (its URDF, sidecar and effort limits);
    the payload change is compiled into MuJoCo from ``config`` (not read from ``robot``)."""

    def __init__(self, robot, config: PlantConfig, ts: float):
        super().__init__(robot, config, ts)  # bounds, buffers, and the Pinocchio substeps
        mujoco = require_mujoco()
        self._mj = mujoco
        self.mj_substeps = mujoco_substeps(self.substeps, ts, config.actuator_tau)
        self.mj_model, self._qadr, self._dadr = build_model(
            robot, ts, self.mj_substeps, config.actuator_tau, config.payload_delta, config.payload_scale)
        self.mj_data = mujoco.MjData(self.mj_model)
        self._lag = config.actuator_tau > 0

    def reset(self, q, v=None, tau=None):
        super().reset(q, v, tau)
        d = self.mj_data
        self._mj.mj_resetData(self.mj_model, d)
        d.qpos[self._qadr] = self.q
        d.qvel[self._dadr] = self.v
        if self._lag:
            d.act[:] = self.tau
        self._mj.mj_forward(self.mj_model, d)

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command u_cmd [N m] (ZOH, clipped)."""
        d = self.mj_data
        d.ctrl[:] = [min(max(x, -lim), lim) for x, lim in zip(u_cmd.tolist(), self._limit_list)]
        self._mj.mj_step(self.mj_model, d, self.mj_substeps)
        self.q[:] = d.qpos[self._qadr]
        self.v[:] = d.qvel[self._dadr]
        self.tau[:] = d.act if self._lag else d.ctrl
        self._check()

    has_kernels = False  # mbctl.compiled.plant_advance refuses it: run it with study.kernels = 'python'

    def linearize(self, q, u, eps: float = 1e-6):
        """MuJoCo's linearisation of the arm at (q, v = 0, applied torque u): the continuous
        (Ac, Bc) on [q; v] with input the joint torques of the actuators, Pinocchio's order.

        Read from ``mujoco.mjd_transitionFD`` (centred finite differences) of one step of
        the semi-implicit Euler integrator with explicit damping, whose velocity rows are
        exactly I + h [da/dq, da/dv] and h da/dtau; the RK4 the plant runs is not
        supported by mjd_transitionFD."""
        mujoco = self._mj
        m = self.mj_model
        d = mujoco.MjData(m)
        saved = (m.opt.integrator, m.opt.disableflags)
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        m.opt.disableflags = saved[1] | int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        try:
            d.qpos[self._qadr] = q
            d.ctrl[:] = u
            if self._lag:
                d.act[:] = u
            mujoco.mj_forward(m, d)
            nv, na = m.nv, m.na
            nx = 2 * nv + na
            A = np.zeros((nx, nx))
            B = np.zeros((nx, m.nu))
            mujoco.mjd_transitionFD(m, d, eps, True, A, B, None, None)
        finally:
            m.opt.integrator, m.opt.disableflags = saved
        h = m.opt.timestep
        n = len(self._qadr)
        qa, va = self._dadr, nv + self._dadr  # MuJoCo's tangent order: [dq (nv); v (nv); act]
        Ac = np.zeros((2 * n, 2 * n))
        Ac[:n, n:] = np.eye(n)
        Ac[n:, :n] = A[np.ix_(va, qa)] / h
        Ac[n:, n:] = (A[np.ix_(va, va)] - np.eye(n)) / h
        if self._lag:  # the torque enters through the filter's state act
            Bc_act = A[np.ix_(va, 2 * nv + np.arange(na))] / h
        else:
            Bc_act = B[va] / h
        Bc = np.vstack([np.zeros((n, Bc_act.shape[1])), Bc_act])
        return Ac, Bc
