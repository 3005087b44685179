"""Generated planar chains for the scaling benchmark: URDF + actuation sidecar.

``write_chain(directory, n)`` writes ``chain<n>.urdf`` and ``chain<n>.toml``: n uniform
rods in the horizontal plane (joint axes along world z, so gravity does no work), the
arm along +y at q = 0 with a point payload on the ``tip`` frame (like robots/twolink).
Joint 1 is driven (effort 3.2 N m, rotor inertia 2.7e-5 kg m^2); joints 2..n are passive
torsional springs with a little viscous damping. The controlled output is ``tip.x``;
q0 = 0 is an equilibrium (springs at rest), so the sidecar gives it as [linearization] q0.
Total length, link mass and payload match the two-link arm of the paper (Table 1), so
every chain reaches the paper's quintic reference (+-0.137 m).
"""

from __future__ import annotations

from pathlib import Path

TOTAL_LENGTH = 0.325  # l1 + l2 of the paper's arm [m]
TOTAL_LINK_MASS = 0.071  # m1 + m2 [kg]
TIP_MASS = 0.250  # payload [kg]
STIFFNESS = 0.1772  # ks of every passive joint [N m/rad]
DAMPING = 2.0e-4  # viscous damping of every passive joint [N m s/rad]


def chain_urdf(n: int) -> str:
    if n < 1:
        raise ValueError(f"a chain needs at least one link, got {n}")
    length = TOTAL_LENGTH / n
    mass = TOTAL_LINK_MASS / n
    inertia = mass * length**2 / 12.0  # slender rod along its local y, about the COM
    lines = ['<?xml version="1.0"?>', f'<robot name="chain{n}">', '  <link name="base_link"/>']
    parent = "base_link"
    for i in range(1, n + 1):
        y = 0.0 if i == 1 else length
        effort = "3.2" if i == 1 else "0"
        lines += [
            f'  <joint name="joint_{i}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link{i}"/>',
            f'    <origin xyz="0 {y!r} 0" rpy="0 0 0"/>',
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="-3.14159" upper="3.14159" effort="{effort}" velocity="50"/>',
            "  </joint>",
            f'  <link name="link{i}">',
            "    <inertial>",
            f'      <origin xyz="0 {length / 2!r} 0" rpy="0 0 0"/>',
            f'      <mass value="{mass!r}"/>',
            f'      <inertia ixx="{inertia!r}" ixy="0" ixz="0" iyy="0" iyz="0" izz="{inertia!r}"/>',
            "    </inertial>",
            "  </link>",
        ]
        parent = f"link{i}"
    lines += [
        '  <joint name="tip_joint" type="fixed">',
        f'    <parent link="{parent}"/>',
        '    <child link="tip"/>',
        f'    <origin xyz="0 {length!r} 0" rpy="0 0 0"/>',
        "  </joint>",
        '  <link name="tip">',
        "    <inertial>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <mass value="{TIP_MASS!r}"/>',
        '      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>',
        "    </inertial>",
        "  </link>",
        "</robot>",
    ]
    return "\n".join(lines) + "\n"


def chain_sidecar(n: int) -> str:
    lines = [
        f"# Actuation sidecar of the generated chain{n}.urdf (benchmarks/chains.py).",
        "[joints.joint_1]",
        "actuated = true",
        "armature = 2.7e-5",
        "damping = 0.0",
        "",
    ]
    for i in range(2, n + 1):
        lines += [
            f"[joints.joint_{i}]",
            "actuated = false",
            f"stiffness = {STIFFNESS!r}",
            "rest = 0.0",
            f"damping = {DAMPING!r}",
            "",
        ]
    lines += [
        "[output]",
        'frames = ["tip"]',
        'axes = ["x"]',
        "",
        "[linearization]",
        f"q0 = [{', '.join(['0.0'] * n)}]",
        "",
    ]
    return "\n".join(lines)


def write_chain(directory: str | Path, n: int) -> Path:
    """Write chain<n>.urdf and its sidecar chain<n>.toml into ``directory``; return the URDF."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    urdf = directory / f"chain{n}.urdf"
    urdf.write_text(chain_urdf(n))
    urdf.with_suffix(".toml").write_text(chain_sidecar(n))
    return urdf
