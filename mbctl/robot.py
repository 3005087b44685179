"""Stage 1 of the pipeline: URDF + actuation sidecar -> Pinocchio model (paper eq. 1).

    M(q) q'' + D q' + K (q - q_rest) + d(q, q') + g(q) = P u

Pinocchio gives M (with the rotor inertia as ``model.armature``), d and g for any serial
chain. The URDF cannot say which joints are driven, what springs and viscous damping act
on them, or which frame axis is the controlled output; a TOML *sidecar* next to the URDF
(``arm.urdf`` -> ``arm.toml``) says that. See ``robots/twolink.toml`` for the format.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl._util import is_number_list, read_toml
from mbctl.errors import RobotError


AXES = {"x": 0, "y": 1, "z": 2}
_JOINT_KEYS = {"actuated", "stiffness", "rest", "damping", "armature", "effort"}
_SIDECAR_SECTIONS = {"joints", "output", "linearization", "frames"}
_FRAME_KEYS = {"parent", "xyz"}
_OUTPUT_KEYS = {"frames", "axes"}
_LINEARIZATION_KEYS = {"q0"}
EXAMPLE_ROBOT_DATA_PREFIX = "example-robot-data:"


@dataclass(frozen=True)
class JointSpec:
    """What the sidecar says about one joint.

    stiffness: spring constant [N m/rad] (or [N/m] for a prismatic joint), >= 0.
    rest: spring rest position [rad] (or [m]).
    damping: viscous damping [N m s/rad], >= 0.
    armature: rotor inertia reflected to the joint [kg m^2], >= 0.
    effort: torque limit [N m] of an actuated joint; None takes the URDF's effort limit.
    """

    name: str
    actuated: bool
    stiffness: float = 0.0
    rest: float = 0.0
    damping: float = 0.0
    armature: float = 0.0
    effort: float | None = None


@dataclass(frozen=True)
class OutputSpec:
    """One controlled output: the world-frame ``axis`` coordinate of ``frame``'s origin [m]."""

    frame: str
    axis: str

    @property
    def label(self) -> str:
        return f"{self.frame}.{self.axis}"


@dataclass(frozen=True)
class Sidecar:
    """The actuation facts of one robot, loaded from its TOML sidecar."""

    path: Path
    joints: dict[str, JointSpec]
    outputs: tuple[OutputSpec, ...]
    q0: tuple[float, ...] | None = None
    # Extra operational frames: name -> (parent frame, offset xyz in it [m]), e.g. a tip
    # point that the URDF does not name.
    frames: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path, text: str | None = None) -> "Sidecar":
        """Parse the sidecar at ``path``, or its contents ``text`` (``path`` then names it)."""
        raw = read_toml(path, RobotError, "sidecar file", text)
        for section in ("frames", "linearization"):
            if section in raw and not isinstance(raw[section], dict):
                raise RobotError(f"{path}: {section} must be a table ([{section}...])")
        _reject_unknown(path, "", raw, _SIDECAR_SECTIONS)
        joints_raw = raw.get("joints")
        if not isinstance(joints_raw, dict) or not joints_raw:
            raise RobotError(f"{path}: missing [joints.<name>] tables (one per URDF joint)")
        joints: dict[str, JointSpec] = {}
        for name, spec in joints_raw.items():
            if not isinstance(spec, dict):
                raise RobotError(f"{path}: joints.{name} must be a table")
            _reject_unknown(path, f"joints.{name}", spec, _JOINT_KEYS)
            if "actuated" not in spec or not isinstance(spec["actuated"], bool):
                raise RobotError(f"{path}: joints.{name}.actuated must be true or false")
            values = {}
            for key in ("stiffness", "rest", "damping", "armature"):
                value = spec.get(key, 0.0)
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    raise RobotError(f"{path}: joints.{name}.{key} = {value!r} is not a number")
                if key != "rest" and value < 0:
                    raise RobotError(
                        f"{path}: joints.{name}.{key} = {value} is negative; expected >= 0"
                    )
                values[key] = float(value)
            if "effort" in spec:
                effort = spec["effort"]
                if not isinstance(effort, (int, float)) or isinstance(effort, bool) or not effort > 0:
                    raise RobotError(f"{path}: joints.{name}.effort = {effort!r}; expected a torque limit > 0 [N m]")
                values["effort"] = float(effort)
            joints[name] = JointSpec(name=name, actuated=spec["actuated"], **values)
        out_raw = raw.get("output")
        if not isinstance(out_raw, dict):
            raise RobotError(f"{path}: missing [output] table with frames = [...] and axes = [...]")
        _reject_unknown(path, "output", out_raw, _OUTPUT_KEYS)
        frames, axes = out_raw.get("frames"), out_raw.get("axes")
        if not isinstance(frames, list) or not isinstance(axes, list) or len(frames) != len(axes):
            raise RobotError(f"{path}: output.frames and output.axes must be lists of equal length")
        for axis in axes:
            if axis not in AXES:
                raise RobotError(f"{path}: output.axes has {axis!r}; expected one of x, y, z")
        outputs = tuple(OutputSpec(str(f), str(a)) for f, a in zip(frames, axes))
        extra = {}
        for name, spec in raw.get("frames", {}).items():
            if not isinstance(spec, dict):
                raise RobotError(f"{path}: frames.{name} must be a table with parent and xyz")
            _reject_unknown(path, f"frames.{name}", spec, _FRAME_KEYS)
            xyz = spec.get("xyz")
            if not isinstance(spec.get("parent"), str) or not (
                isinstance(xyz, list) and len(xyz) == 3 and all(isinstance(v, (int, float)) for v in xyz)
            ):
                raise RobotError(
                    f"{path}: frames.{name} needs parent = \"<frame>\" and xyz = [x, y, z] [m]"
                )
            extra[name] = (spec["parent"], tuple(float(v) for v in xyz))
        lin = raw.get("linearization", {})
        _reject_unknown(path, "linearization", lin, _LINEARIZATION_KEYS)
        q0 = lin.get("q0")
        if q0 is not None:
            if not is_number_list(q0):
                raise RobotError(f"{path}: linearization.q0 must be a list of numbers [rad]")
            q0 = tuple(float(v) for v in q0)
        return cls(path=path, joints=joints, outputs=outputs, q0=q0, frames=extra)


def _reject_unknown(path: Path, where: str, table: dict, allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise RobotError(
                f"{path}: unknown key {prefix}{key}; expected one of {', '.join(sorted(allowed))}"
            )


def _urdf_link_mass(urdf: Path, link: str, text: str | None = None) -> float:
    """The <mass> of ``link`` in the URDF file (or its contents ``text``) [kg] (the
    payload of an output frame)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(urdf).getroot() if text is None else ET.fromstring(text)
    for node in root.iter("link"):
        if node.get("name") == link:
            mass = node.find("inertial/mass")
            if mass is not None:
                return float(mass.get("value", 0.0))
    raise RobotError(
        f"{urdf}: payload_scale needs a URDF link named {link!r} with an <inertial><mass>; "
        "use payload_delta [kg] instead"
    )


def example_robot_data_dir() -> Path:
    """Where the ``example-robot-data`` wheel installs its robots."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:  # pragma: no cover
        raise RobotError("example-robot-data is not installed") from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():  # pragma: no cover
        raise RobotError(f"example-robot-data has no robots folder at {root}")
    return root


def resolve_urdf(spec: str | Path) -> Path:
    """A URDF path, or ``example-robot-data:<dir>/urdf/<file>.urdf`` for the shipped robots."""
    text = str(spec)
    if text.startswith(EXAMPLE_ROBOT_DATA_PREFIX):
        rel = text[len(EXAMPLE_ROBOT_DATA_PREFIX):]
        path = example_robot_data_dir() / rel
        if not path.is_file():
            raise RobotError(
                f"{text}: no such file in example-robot-data (looked at {path}); "
                "give the path relative to its robots/ folder, e.g. "
                "example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf"
            )
        return path
    path = Path(text)
    if not path.is_file():
        raise RobotError(f"{path}: URDF file not found")
    return path


def default_sidecar_path(urdf: Path, spec: str | Path | None = None) -> Path:
    """``arm.urdf`` -> ``arm.toml`` beside it. For ``example-robot-data:...`` URDFs, which
    live in the installed package, the sidecar is ``robots/<name>.toml`` under the
    current directory."""
    if spec is not None and str(spec).startswith(EXAMPLE_ROBOT_DATA_PREFIX):
        return Path("robots") / f"{urdf.stem}.toml"
    return urdf.with_suffix(".toml")


@contextlib.contextmanager
def _quiet_stderr():
    """urdfdom prints parse errors on the C stderr; we report them ourselves, in one line."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):  # pragma: no cover - no real stderr
        yield
        return
    saved = os.dup(fd)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)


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
        """Load ``urdf`` and its sidecar (default: same name, ``.toml``).

        urdf_text, sidecar_text: the contents of the files, read elsewhere (a sweep ships
            them to workers that do not share the file system); ``urdf`` and ``sidecar``
            then only name them in messages and nothing is read from disk.

        payload_delta: extra point mass [kg] on the first output frame (model mismatch).
        payload_scale: factor on the URDF mass of the first output frame's link (the
            payload), applied as a point mass at that frame (model mismatch).
        stiffness_scale: factor on every spring stiffness (model mismatch), > 0.
        """
        import pinocchio as pin

        urdf_path = resolve_urdf(urdf) if urdf_text is None else Path(str(urdf))
        if sidecar is None:
            sidecar_path = default_sidecar_path(urdf_path, urdf)
            if sidecar_text is None and not sidecar_path.is_file():
                raise RobotError(
                    f"{urdf_path}: no actuation sidecar; create {sidecar_path} with a "
                    "[joints.<name>] table per joint (actuated = true|false, stiffness, "
                    "armature, damping) and [output] frames/axes (see robots/twolink.toml)"
                )
        else:
            sidecar_path = Path(sidecar)
        side = Sidecar.load(sidecar_path, sidecar_text)
        try:
            with _quiet_stderr():
                if urdf_text is None:
                    model = pin.buildModelFromUrdf(str(urdf_path))
                else:
                    model = pin.buildModelFromXML(urdf_text)
        except Exception as exc:  # Pinocchio raises ValueError/RuntimeError by version
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RobotError(f"{urdf_path}: not a valid URDF ({first})") from None
        if stiffness_scale <= 0:
            raise RobotError(f"stiffness_scale = {stiffness_scale}; expected > 0")
        if payload_scale != 1.0:
            frame = side.outputs[0].frame
            payload_delta += (payload_scale - 1.0) * _urdf_link_mass(urdf_path, frame, urdf_text)
        return cls._build(urdf_path, side, model, payload_delta, stiffness_scale)

    @classmethod
    def _build(cls, urdf_path, side: Sidecar, model, payload_delta, stiffness_scale) -> "Robot":
        import pinocchio as pin

        names = tuple(model.names[1:])
        for jid in range(1, model.njoints):
            if model.nqs[jid] != 1 or model.nvs[jid] != 1:
                raise RobotError(
                    f"{urdf_path}: joint {model.names[jid]!r} has {model.nqs[jid]} position "
                    "coordinates; mbctl supports serial chains of 1-DoF revolute or "
                    "prismatic joints (use type=\"revolute\" with limits, not \"continuous\")"
                )
        for name in side.joints:
            if name not in names:
                raise RobotError(
                    f"{side.path}: joints.{name} does not exist in {urdf_path.name}; "
                    f"its movable joints are {', '.join(names)}"
                )
        for name in names:
            if name not in side.joints:
                raise RobotError(
                    f"{side.path}: URDF joint {name!r} is not described; add [joints.{name}] "
                    "with actuated = true or false"
                )
        n = model.nv
        specs = [side.joints[name] for name in names]
        actuated = [i for i, s in enumerate(specs) if s.actuated]
        if not actuated:
            raise RobotError(f"{side.path}: no joint has actuated = true")
        if len(side.outputs) != len(actuated):
            raise RobotError(
                f"{side.path}: {len(side.outputs)} output(s) for {len(actuated)} actuated "
                "joint(s); mbctl controls n_out = n_in outputs"
            )
        for name, (parent, xyz) in side.frames.items():
            if model.existFrame(name):
                raise RobotError(f"{side.path}: frames.{name} already exists in {urdf_path.name}")
            if not model.existFrame(parent):
                raise RobotError(
                    f"{side.path}: frames.{name}.parent = {parent!r} does not exist in {urdf_path.name}"
                )
            pf = model.frames[model.getFrameId(parent)]
            placement = pf.placement * pin.SE3(np.eye(3), np.array(xyz))
            model.addFrame(pin.Frame(name, pf.parentJoint, model.getFrameId(parent), placement, pin.FrameType.OP_FRAME))
        frame_ids = []
        for out in side.outputs:
            if not model.existFrame(out.frame):
                frames = sorted({f.name for f in model.frames if f.name != "universe"})
                raise RobotError(
                    f"{side.path}: output frame {out.frame!r} does not exist in "
                    f"{urdf_path.name}; its frames are {', '.join(frames)}"
                )
            frame_ids.append(model.getFrameId(out.frame))
        if payload_delta != 0.0:
            frame = model.frames[frame_ids[0]]
            total = model.inertias[frame.parentJoint].mass + payload_delta
            if total <= 0:
                raise RobotError(f"payload_delta = {payload_delta} kg leaves no mass on the output link")
            point = pin.Inertia(payload_delta, frame.placement.translation, np.zeros((3, 3)))
            model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + point
        P = np.zeros((n, len(actuated)))
        for col, i in enumerate(actuated):
            P[i, col] = 1.0
        K = np.diag([s.stiffness * stiffness_scale for s in specs])
        D = np.diag([s.damping for s in specs])
        model.armature = np.array([s.armature for s in specs])
        # Viscous damping stays in D and is applied by mbctl (Pinocchio's ABA ignores
        # model.damping); leaving model.damping at zero keeps it from counting twice.
        effort = np.array(model.effortLimit)[actuated].astype(float)
        for col, i in enumerate(actuated):
            if specs[i].effort is not None:
                effort[col] = specs[i].effort
                model.effortLimit[i] = specs[i].effort
            elif not effort[col] > 0:
                raise RobotError(
                    f"{urdf_path}: actuated joint {names[i]!r} has effort limit {effort[col]:g} in "
                    f"the URDF; give its torque limit as joints.{names[i]}.effort in {side.path}"
                )
        return cls(
            urdf_path=urdf_path,
            sidecar=side,
            model=model,
            joint_names=names,
            P=P,
            K=K,
            D=D,
            q_rest=np.array([s.rest for s in specs]),
            effort_limit=effort,
            output_frame_ids=tuple(frame_ids),
            output_axes=tuple(AXES[o.axis] for o in side.outputs),
        )

    # ------------------------------------------------------------------ sizes
    def __post_init__(self):
        # (j, frame id, axis) of each output, for the per-step forward kinematics
        self._output_triples = tuple(
            (j, f, a) for j, (f, a) in enumerate(zip(self.output_frame_ids, self.output_axes))
        )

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
        return self.q_rest.copy()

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
        without allocation, as the control loop needs."""
        import pinocchio as pin

        if data is None:
            data = self.new_data()
        if out is None:
            out = np.empty(self.n_out)
        model = self.model
        pin.forwardKinematics(model, data, q if isinstance(q, np.ndarray) else np.asarray(q, float))
        place = pin.updateFramePlacement
        for j, f, a in self._output_triples:
            out[j] = place(model, data, f).translation[a]
        return out

    def outputs_along(self, Q: np.ndarray) -> np.ndarray:
        """y(q) for every row of ``Q`` (steps x n) [m]."""
        data = self.new_data()
        out = np.empty((Q.shape[0], self.n_out))
        for k, q in enumerate(Q):
            self.outputs(q, data, out[k])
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
            rows.append(J[a])
        return np.array(rows)

    # ------------------------------------------------------------------ statics
    def static_residual(self, q, data=None) -> tuple[np.ndarray, np.ndarray]:
        """(u0, r): the actuator torque that best holds q at rest, and the residual
        generalised force [N m] that no actuator can supply (zero at an equilibrium)."""
        tau = self.gravity(q, data) + self.K @ (np.asarray(q) - self.q_rest)
        u0, *_ = np.linalg.lstsq(self.P, tau, rcond=None)
        return u0, tau - self.P @ u0

    def find_equilibrium(self, q, *, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
        """Solve the passive coordinates for static balance, actuated ones held at ``q``."""
        import pinocchio as pin

        q = np.array(q, float)
        data = self.new_data()
        p = self.passive
        _, r = self.static_residual(q, data)
        for _ in range(max_iter):
            norm = np.max(np.abs(r[p]), initial=0.0)
            if norm < tol:
                return q
            dg = pin.computeGeneralizedGravityDerivatives(self.model, data, q)
            J = (dg + self.K)[np.ix_(p, p)]
            step = np.linalg.lstsq(J, r[p], rcond=None)[0]
            # Damped Newton: halve the step until the residual decreases.
            alpha = 1.0
            while True:
                trial = q.copy()
                trial[p] -= alpha * step
                _, r_trial = self.static_residual(trial, data)
                if np.max(np.abs(r_trial[p])) < norm or alpha < 1e-6:
                    break
                alpha *= 0.5
            q, r = trial, r_trial
        raise RobotError(
            f"no equilibrium found near q = {np.round(q, 6).tolist()}: passive residual "
            f"{np.abs(r[p]).max():.3e} N m after {max_iter} Newton steps"
        )

    def pose_for_output(self, y, q_guess=None, *, tol: float = 1e-12, max_iter: int = 100):
        """A static pose whose outputs equal ``y`` [m], passive joints in balance."""
        q = np.array(self.default_q0() if q_guess is None else q_guess, float)
        y = np.atleast_1d(np.asarray(y, float))
        data = self.new_data()
        a, p = self.actuated, self.passive
        for _ in range(max_iter):
            q = self.find_equilibrium(q)
            err = self.outputs(q, data) - y
            if np.max(np.abs(err)) < tol:
                return q
            # Passive joints follow the actuated ones at equilibrium: dq_p = -Kpp^-1 Kpa dq_a.
            import pinocchio as pin

            Ks = pin.computeGeneralizedGravityDerivatives(self.model, data, q) + self.K
            S = np.eye(self.n)[:, a]
            if p.size:
                S[p] = -np.linalg.solve(Ks[np.ix_(p, p)], Ks[np.ix_(p, a)])
            J = self.output_jacobian(q, data) @ S
            q[a] -= np.linalg.lstsq(J, err, rcond=None)[0]
        raise RobotError(f"output {y.tolist()} m is out of reach of {self.urdf_path.name}")
