"""Loading an arm: URDF + sidecar -> the checked Pinocchio model that
:class:`mbctl.robot.Robot` wraps (``Robot.load`` calls :func:`load`). Every check of the
files lives here: links and masses, mimic and continuous joints, locked joints, limits,
and the physical plausibility of the chain; each refusal is one :class:`RobotError` line
naming the file and what to write instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mbctl.errors import RobotError
from mbctl.sidecar import AXES, Sidecar
from mbctl.sources import _quiet_stderr, default_sidecar_path, is_sdf, resolve_urdf, urdf_error


def _link_mass(model, frame_id: int) -> tuple[str, float]:
    """(name, mass [kg]) of the URDF link that is the frame ``frame_id`` (0 for a frame
    that is not a link: a joint, or an operational frame of the sidecar).

    Pinocchio merges a link hung on a fixed joint into the body of its moving parent joint
    (``model.inertias[joint]``), and keeps that link's own inertia on the FIXED_JOINT frame
    in front of it. So a link's own mass is that frame's inertia when the link hangs on a
    fixed joint, and otherwise the joint body's mass less every fixed child merged into it.
    """
    import pinocchio as pin

    frames = model.frames
    body = frames[frame_id]
    if body.type != pin.FrameType.BODY:  # a joint or an operational frame: no link of its own
        return body.name, 0.0
    parent = frames[body.parentFrame]
    if parent.type == pin.FrameType.FIXED_JOINT:
        return body.name, float(parent.inertia.mass)
    joint = body.parentJoint
    merged = sum(float(fr.inertia.mass) for fr in frames
                 if fr.type == pin.FrameType.FIXED_JOINT and fr.parentJoint == joint)
    return body.name, float(model.inertias[joint].mass) - merged


def _moving_link(model, joint: int) -> str:
    """The URDF link a moving joint carries (its BODY frame)."""
    import pinocchio as pin

    for fr in model.frames:
        if fr.type == pin.FrameType.BODY and fr.parentJoint == joint and \
                model.frames[fr.parentFrame].type == pin.FrameType.JOINT:
            return fr.name
    return model.names[joint]


def _check_links(urdf_path: Path, model) -> None:
    """Every URDF link has a mass >= 0 (checked before any payload change)."""
    import pinocchio as pin

    for j in range(1, model.njoints):
        link = _moving_link(model, j)
        if model.existFrame(link):
            _, own = _link_mass(model, model.getFrameId(link))
            if not own >= -1e-12:
                raise RobotError(f"{urdf_path}: link {link!r} has mass {own:g} kg; expected >= 0")
    for fr in model.frames:  # links hung on fixed joints keep their own inertia here
        if fr.type == pin.FrameType.FIXED_JOINT and not float(fr.inertia.mass) >= 0:
            child = next((c.name for c in model.frames if c.parentFrame == model.getFrameId(fr.name)
                          and c.type == pin.FrameType.BODY), fr.name)
            raise RobotError(f"{urdf_path}: link {child!r} has mass {fr.inertia.mass:g} kg; expected >= 0")


def _refuse_mimic(urdf_path: Path, urdf_text: str | None, movable: set) -> None:
    """A ``<mimic>`` joint is coupled to another; mbctl models every joint as independent,
    so a URDF whose mimic joint stays ``movable`` (not locked by the sidecar) is refused,
    naming the joint (not treated as independent in silence)."""
    import xml.etree.ElementTree as ET

    try:
        text = urdf_text if urdf_text is not None else Path(urdf_path).read_text()
        root = ET.fromstring(text)
    except (OSError, ET.ParseError, UnicodeDecodeError):
        return  # Pinocchio parsed it: nothing more to say here
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None and joint.get("name") in movable:
            raise RobotError(
                f"{urdf_path}: joint {joint.get('name')!r} mimics joint {mimic.get('joint')!r} (<mimic>); "
                "mbctl models every joint as independent and does not support mimic joints: remove the "
                "<mimic> element (an independent joint) or make the joint fixed"
            )


def _check_limits(urdf_path: Path, side, model, names, specs) -> None:
    """Poses mbctl starts from lie inside the joints' limits: a spring's rest angle of a
    passive joint, and the sidecar's linearization.q0."""
    lo = np.array(model.lowerPositionLimit, float)
    hi = np.array(model.upperPositionLimit, float)
    unset = ~(lo < hi) | ~np.isfinite(lo) | ~np.isfinite(hi)  # "no limit" (lower = upper = 0)
    lo[unset], hi[unset] = -np.inf, np.inf
    for i, (name, spec) in enumerate(zip(names, specs)):
        if not spec.actuated and not lo[i] <= spec.rest <= hi[i]:
            raise RobotError(
                f"{side.path}: joints.{name}.rest = {spec.rest:g} lies outside the joint's limits "
                f"[{lo[i]:g}, {hi[i]:g}] in {urdf_path.name}; give a rest angle inside them"
            )
    if side.q0 is not None and len(side.q0) == len(names):
        for i, name in enumerate(names):
            if not lo[i] <= side.q0[i] <= hi[i]:
                raise RobotError(
                    f"{side.path}: linearization.q0 puts joint {name!r} at {side.q0[i]:g}, outside its "
                    f"limits [{lo[i]:g}, {hi[i]:g}] in {urdf_path.name}"
                )


def _check_physical(urdf_path: Path, model, names, q) -> None:
    """A robot mbctl can simulate: every moving body (a link with the links fixed to it,
    and any payload) has a mass > 0 and a positive semi-definite rotational inertia, and
    the mass matrix (armature included) is positive definite at ``q``."""
    import pinocchio as pin

    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        link = _moving_link(model, j)
        mass = float(inertia.mass)
        rot = np.asarray(inertia.inertia, float)
        if not (np.isfinite(mass) and mass > 0):
            raise RobotError(
                f"{urdf_path}: link {link!r}, moved by joint {names[j - 1]!r}, has mass {mass:g} kg "
                "(with the links fixed to it); expected > 0: give it an <inertial> with a <mass>"
            )
        eig = np.linalg.eigvalsh(0.5 * (rot + rot.T)) if np.all(np.isfinite(rot)) else np.array([np.nan])
        if not np.all(eig >= -1e-12 * max(1.0, float(np.nanmax(np.abs(eig), initial=1.0)))):
            raise RobotError(
                f"{urdf_path}: link {link!r} has a rotational inertia with eigenvalues "
                f"{np.round(eig, 9).tolist()} kg m^2; expected >= 0 (check its <inertia>)"
            )
    armature = np.asarray(model.armature, float)
    bad = np.flatnonzero(~np.isfinite(armature) | (armature < 0))
    if bad.size:
        i = int(bad[0])
        raise RobotError(f"joint {names[i]!r} has armature {armature[i]:g} kg m^2; expected a finite number >= 0")
    data = model.createData()
    M = pin.crba(model, data, np.asarray(q, float))
    M = np.triu(M) + np.triu(M, 1).T
    if not np.all(np.isfinite(M)):
        raise RobotError(f"{urdf_path}: the mass matrix at q = {np.round(q, 6).tolist()} is not finite")
    for k in range(1, M.shape[0] + 1):  # the first leading block that is not definite names the joint
        lead = M[:k, :k]
        try:
            np.linalg.cholesky(lead)
            ok = np.linalg.cond(lead) < 1e12
        except np.linalg.LinAlgError:
            ok = False
        if not ok:
            raise RobotError(
                f"{urdf_path}: the mass matrix is singular or not positive definite at q = "
                f"{np.round(q, 6).tolist()} (from joint {names[k - 1]!r}: its diagonal is "
                f"{M[k - 1, k - 1]:.4g} kg m^2); give the links it moves mass and inertia off its "
                "axis, or the joint an armature"
            )


def _unwrap_continuous(urdf_path: Path, model, urdf_text: str | None):
    """A URDF ``continuous`` joint is read as a revolute joint without position limits
    (Pinocchio models it by (cos, sin), two coordinates; mbctl's chains have one angle per
    joint). Returns the model and a note per joint so read."""
    import pinocchio as pin

    wrapped = [model.names[j] for j in range(1, model.njoints) if model.nqs[j] == 2 and model.nvs[j] == 1]
    if not wrapped:
        return model, []
    import xml.etree.ElementTree as ET

    text = urdf_text if urdf_text is not None else Path(urdf_path).read_text()
    root = ET.fromstring(text)
    for joint in root.findall("joint"):
        if joint.get("type") == "continuous":
            joint.set("type", "revolute")
            limit = joint.find("limit")
            if limit is None:
                limit = ET.SubElement(joint, "limit", {"effort": "0", "velocity": "0"})
            limit.set("lower", "0")  # lower = upper: no position limit (as mbctl reads URDFs)
            limit.set("upper", "0")
    with _quiet_stderr():
        model = pin.buildModelFromXML(ET.tostring(root, encoding="unicode"))
    return model, [f"joint {name!r} is continuous; read as revolute, one angle [rad] without limits"
                   for name in wrapped]


def _lock_joints(urdf_path: Path, side: Sidecar, model):
    """Remove the locked joints from ``model`` (``pin.buildReducedModel``): the ones the
    sidecar gives ``locked = <position>``, and every movable joint it does not name, at 0
    (the URDF's zero position), with a note. Returns the model and the notes."""
    import pinocchio as pin

    names = list(model.names[1:])
    for name in side.locked:
        if name not in names:
            raise RobotError(
                f"{side.path}: joints.{name} does not exist in {urdf_path.name}; "
                f"its movable joints are {', '.join(names)}"
            )
    unnamed = [name for name in names if name not in side.joints]
    locks = {**side.locked, **{name: 0.0 for name in unnamed}}
    if not locks:
        return model, []
    if len(locks) == len(names):
        raise RobotError(
            f"{side.path}: every joint of {urdf_path.name} is locked ({', '.join(names)}); "
            "give at least one [joints.<name>] table with actuated = true"
        )
    q_ref = pin.neutral(model)
    for name, position in locks.items():
        jid = model.getJointId(name)
        q_ref[model.idx_qs[jid]] = position
    # buildReducedModel keeps the moving joints' limits; armature and damping are the
    # sidecar's (set in _build), so the reduced model's are overwritten there.
    reduced = pin.buildReducedModel(model, [model.getJointId(name) for name in locks], q_ref)
    notes = []
    if unnamed:
        notes.append(
            f"{side.path.name} does not name {', '.join(unnamed)}: locked at 0 (give "
            "[joints.<name>] locked = <position> to lock elsewhere, or actuated = true|false to keep)"
        )
    return reduced, notes


# Units of a joint's quantities by its kind: a revolute joint's coordinate is an angle, a
# prismatic joint's a length, and every force, stiffness, damping and inertia follows.
UNITS = {
    "revolute": {"q": "rad", "v": "rad/s", "effort": "N m", "stiffness": "N m/rad",
                 "damping": "N m s/rad", "armature": "kg m^2"},
    "prismatic": {"q": "m", "v": "m/s", "effort": "N", "stiffness": "N/m",
                  "damping": "N s/m", "armature": "kg"},
}


def joint_kind(model, jid: int) -> str:
    """"revolute" or "prismatic": the kind of the 1-DoF joint ``jid`` of a Pinocchio model."""
    short = model.joints[jid].shortname()
    return "prismatic" if short.startswith("JointModelP") else "revolute"


def load(cls, urdf, sidecar, *, payload_delta: float, payload_scale: float, stiffness_scale: float,
         urdf_text: str | None, sidecar_text: str | None):
    """``cls`` (a :class:`mbctl.robot.Robot`) from ``urdf`` and its sidecar (default: same
    name, ``.toml``), every file checked: the arguments are :meth:`mbctl.robot.Robot.load`'s."""
    import pinocchio as pin

    urdf_path = resolve_urdf(urdf) if urdf_text is None else Path(str(urdf))
    if is_sdf(urdf_path, urdf_text):  # before the sidecar: an SDF has none to look for
        raise RobotError(f"{urdf_path}: SDF is not supported; convert it to URDF (mbctl reads URDF only)")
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
    stderr: list[str] = []
    try:
        with _quiet_stderr() as stderr:
            if urdf_text is None:
                model = pin.buildModelFromUrdf(str(urdf_path))
            else:
                model = pin.buildModelFromXML(urdf_text)
    except Exception as exc:  # Pinocchio raises ValueError/RuntimeError by version
        # urdfdom prints its reason on the C stderr; Pinocchio's exception only says "not valid"
        raise RobotError(urdf_error(urdf_path, "".join(stderr), exc)) from None
    # urdfdom reports some errors (a mass that is not a number) only on stderr, and
    # Pinocchio then builds the link without it: refuse that URDF too.
    if "Error:" in "".join(stderr):
        raise RobotError(urdf_error(urdf_path, "".join(stderr)))
    model, notes = _unwrap_continuous(urdf_path, model, urdf_text)
    model, locked_notes = _lock_joints(urdf_path, side, model)
    notes += locked_notes
    _refuse_mimic(urdf_path, urdf_text, set(model.names[1:]))
    if not stiffness_scale > 0 or not np.isfinite(stiffness_scale):
        raise RobotError(f"stiffness_scale = {stiffness_scale}; expected a finite number > 0")
    for key, value in (("payload_delta", payload_delta), ("payload_scale", payload_scale)):
        if not np.isfinite(value):
            raise RobotError(f"{key} = {value}; expected a finite number")
    robot = build(cls, urdf_path, side, model, payload_delta, stiffness_scale, payload_scale)
    robot.notes = tuple(notes)
    return robot

def build(cls, urdf_path, side: Sidecar, model, payload_delta, stiffness_scale,
          payload_scale: float = 1.0):
    """``cls`` (a :class:`mbctl.robot.Robot`) from a loaded Pinocchio model and its sidecar:
    P, K, D, the rest pose, the effort limits and the output frames, every value checked."""
    import pinocchio as pin

    names = tuple(model.names[1:])
    for jid in range(1, model.njoints):
        if model.nqs[jid] != 1 or model.nvs[jid] != 1:
            raise RobotError(
                f"{urdf_path}: joint {model.names[jid]!r} has {model.nqs[jid]} position "
                "coordinates; mbctl supports serial chains of 1-DoF revolute or "
                "prismatic joints (use type=\"revolute\" with limits, not \"continuous\")"
            )
    for name in side.moving:
        if name not in names:
            raise RobotError(
                f"{side.path}: joints.{name} does not exist in {urdf_path.name}; "
                f"its movable joints are {', '.join(names)}"
            )
    for name in names:
        if name not in side.moving:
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
    _check_links(urdf_path, model)
    if payload_scale != 1.0:  # the URDF mass of the output link, scaled
        link, mass = _link_mass(model, frame_ids[0])
        if not mass > 0:
            raise RobotError(
                f"{urdf_path}: payload_scale needs the output frame {link!r} to be a URDF link "
                f"with an <inertial><mass> (it has {mass:g} kg); use payload_delta [kg] instead"
            )
        payload_delta += (payload_scale - 1.0) * mass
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
    # The URDF's <dynamics damping> is each joint's default; the sidecar overrides it.
    urdf_damping = np.array(model.damping, float)
    D = np.diag([urdf_damping[i] if s.damping is None else s.damping for i, s in enumerate(specs)])
    sources = {names[i]: {"damping": "urdf" if s.damping is None else "sidecar"} for i, s in enumerate(specs)}
    model.armature = np.array([s.armature for s in specs])
    # Viscous damping stays in D and is applied by mbctl (Pinocchio's ABA ignores
    # model.damping); zeroing model.damping keeps it from counting twice.
    model.damping = np.zeros(n)
    effort = np.array(model.effortLimit)[actuated].astype(float)
    for col, i in enumerate(actuated):
        sources[names[i]]["effort"] = "urdf" if specs[i].effort is None else "sidecar"
        if specs[i].effort is not None:
            effort[col] = specs[i].effort
            model.effortLimit[i] = specs[i].effort
        elif not effort[col] > 0:
            raise RobotError(
                f"{urdf_path}: actuated joint {names[i]!r} has effort limit {effort[col]:g} in "
                f"the URDF; give its torque limit as joints.{names[i]}.effort in {side.path}"
            )
    _check_limits(urdf_path, side, model, names, specs)
    q_check = np.array(side.q0) if side.q0 is not None and len(side.q0) == n else np.array(
        [s.rest for s in specs])
    _check_physical(urdf_path, model, names, q_check)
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
        sources=sources,
        joint_kinds=tuple(joint_kind(model, j) for j in range(1, model.njoints)),
    )
