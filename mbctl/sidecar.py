"""The actuation sidecar: the facts about a robot that a URDF cannot say.

A TOML file next to the URDF (``arm.urdf`` -> ``arm.toml``) says which joints are driven,
what springs, viscous damping and rotor inertia act on them, which frame axes are the
controlled outputs, and optionally the linearisation pose, extra operational frames and the
default study. See ``robots/twolink.toml`` for the format. Its schema (unknown keys, types,
finiteness) is :mod:`mbctl.schema`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mbctl import schema
from mbctl._util import read_toml
from mbctl.errors import RobotError


AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class JointSpec:
    """What the sidecar says about one joint.

    stiffness: spring constant [N m/rad] (or [N/m] for a prismatic joint), >= 0.
    rest: spring rest position [rad] (or [m]).
    damping: viscous damping [N m s/rad], >= 0; None takes the URDF's <dynamics damping>
        (0 when the URDF gives none).
    armature: rotor inertia reflected to the joint [kg m^2], >= 0.
    effort: torque limit [N m] (or force limit [N]) of an actuated joint; None takes the
        URDF's effort limit.
    resolution: one encoder count of this joint [rad] (or [m] for a prismatic joint), >= 0
        (0: not quantised); None takes the study's (sensors.encoder_ppr for a revolute
        joint, sensors.linear_resolution for a prismatic one).
    locked: the joint is removed from the model, held at this position [rad] (or [m])
        (Pinocchio's reduced model); a locked table has no other key. ``actuated`` is
        then False and means nothing.
    """

    name: str
    actuated: bool
    stiffness: float = 0.0
    rest: float = 0.0
    damping: float | None = None
    armature: float = 0.0
    effort: float | None = None
    resolution: float | None = None
    locked: float | None = None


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
    # The study `mbctl study <urdf>` runs when given no study file (absolute path), or None
    # for one derived from the arm (mbctl.defaults).
    default_study: Path | None = None

    @classmethod
    def load(cls, path: Path, text: str | None = None) -> "Sidecar":
        """Parse the sidecar at ``path``, or its contents ``text`` (``path`` then names it)."""
        raw = read_toml(path, RobotError, "sidecar file", text)
        try:
            return cls._from_table(path, raw)
        except RobotError as exc:
            raise RobotError(f"{path}: {exc}") from None

    @property
    def moving(self) -> dict[str, JointSpec]:
        """The joints the sidecar keeps in the model (every joint not locked)."""
        return {name: spec for name, spec in self.joints.items() if spec.locked is None}

    @property
    def locked(self) -> dict[str, float]:
        """Joint name -> the position it is locked at [rad or m], as the sidecar says."""
        return {name: spec.locked for name, spec in self.joints.items() if spec.locked is not None}

    @classmethod
    def _from_table(cls, path: Path, raw: dict) -> "Sidecar":
        raw = schema.check_table(raw, SIDECAR_SCHEMA, "", error=RobotError)
        joints_raw = raw.get("joints")
        if not joints_raw:
            raise RobotError("missing [joints.<name>] tables (one per URDF joint of interest)")
        joints: dict[str, JointSpec] = {}
        for name, spec in joints_raw.items():
            if isinstance(spec, dict) and "locked" in spec:
                values = schema.check_table(spec, JOINT_SCHEMA, f"joints.{name}.", error=RobotError)
                other = sorted(set(values) - {"locked"})
                if other:
                    raise RobotError(
                        f"joints.{name} is locked = {values['locked']:g} and also gives {', '.join(other)}; "
                        "a locked joint is removed from the model: give locked alone, or remove it"
                    )
                joints[name] = JointSpec(name=name, actuated=False, locked=values["locked"])
                continue
            values = schema.check_table(spec, JOINT_SCHEMA, f"joints.{name}.", error=RobotError,
                                        required=("actuated",),
                                        hints={"actuated": "true or false (or locked = <angle> to remove it)"})
            for key in ("stiffness", "damping", "armature", "resolution"):
                if (values.get(key) or 0.0) < 0:
                    raise RobotError(f"joints.{name}.{key} = {values[key]} is negative; expected >= 0")
            if "effort" in values and not values["effort"] > 0:
                raise RobotError(f"joints.{name}.effort = {values['effort']}; expected a limit > 0 "
                                 "[N m, or N on a prismatic joint]")
            joints[name] = JointSpec(name=name, **values)
        if "output" not in raw:
            raise RobotError("missing [output] table with frames = [...] and axes = [...]")
        out = schema.check_table(raw["output"], OUTPUT_SCHEMA, "output.", error=RobotError,
                                 required=("frames", "axes"))
        frames, axes = out["frames"], out["axes"]
        if len(frames) != len(axes):
            raise RobotError("output.frames and output.axes must be lists of equal length")
        for axis in axes:
            if axis not in AXES:
                raise RobotError(f"output.axes has {axis!r}; expected one of x, y, z")
        outputs = tuple(OutputSpec(f, a) for f, a in zip(frames, axes))
        extra = {}
        for name, spec in raw.get("frames", {}).items():
            values = schema.check_table(spec, FRAME_SCHEMA, f"frames.{name}.", error=RobotError,
                                        required=("parent", "xyz"))
            extra[name] = (values["parent"], tuple(values["xyz"]))
        lin = schema.check_table(raw.get("linearization", {}), LINEARIZATION_SCHEMA, "linearization.",
                                 error=RobotError)
        q0 = tuple(lin["q0"]) if "q0" in lin else None
        defaults = schema.check_table(raw.get("defaults", {}), DEFAULTS_SCHEMA, "defaults.", error=RobotError)
        default_study = None
        if defaults.get("study"):  # relative to the sidecar; checked when used
            default_study = (Path(path).parent / defaults["study"]).resolve()
        return cls(path=path, joints=joints, outputs=outputs, q0=q0, frames=extra,
                   default_study=default_study)


# The sidecar's schema (see mbctl.schema): unknown keys, types and finiteness.
SIDECAR_SCHEMA = {
    "joints": schema.Table(),
    "output": schema.Table(),
    "linearization": schema.Table(),
    "frames": schema.Table(),
    "defaults": schema.Table(),
}
DEFAULTS_SCHEMA = {"study": schema.Str()}
JOINT_SCHEMA = schema.schema_of(JointSpec, exclude=("name",))
OUTPUT_SCHEMA = {"frames": schema.StrList(), "axes": schema.StrList()}
FRAME_SCHEMA = {"parent": schema.Str(), "xyz": schema.NumberList(3)}
LINEARIZATION_SCHEMA = {"q0": schema.NumberList()}
