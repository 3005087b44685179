<?xml version="1.0"?>
<!--
  Two-link underactuated arm of "MPC with Embedded Reference Dynamics", Table 1.

  Joint A (joint_A) is driven by a DC motor (rotor inertia Jm, |tau| <= 3.2 N m).
  Joint B (joint_B) is passive, with a torsional spring ks = 0.1772 N m/rad.
  Rotor inertia, spring, and which joints are passive live in the sidecar twolink.toml,
  because a URDF cannot express them.

  Modelling assumptions (the paper does not state them):
  - The arm moves in the horizontal plane: both joint axes are along world z, so gravity
    (along -z) does no work and g(q) = 0.
  - The links are uniform slender rods along their local +y axis:
    COM at l/2, Ixx = Izz = m l^2 / 12 about the COM, Iyy = 0.
  - The payload m_tip = 0.250 kg is a point mass on the `tip` frame, at the end of link 2.
  - At q = 0 the arm points along world +y, so the controlled output is the tip's world x.

  Values: m1 = 0.050 kg, l1 = 0.170 m, m2 = 0.021 kg, l2 = 0.155 m.
-->
<robot name="twolink">
  <link name="base_link"/>

  <joint name="joint_A" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="3.2" velocity="50"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0 0.085 0" rpy="0 0 0"/>
      <mass value="0.050"/>
      <inertia ixx="1.2041666666666667e-04" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2041666666666667e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0.085 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.170"/></geometry>
      <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="joint_B" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.170 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0 0.0775 0" rpy="0 0 0"/>
      <mass value="0.021"/>
      <inertia ixx="4.204375e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="4.204375e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.0775 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.004" length="0.155"/></geometry>
      <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>
    </visual>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="0 0.155 0" rpy="0 0 0"/>
  </joint>

  <!-- Payload: a point mass (zero rotational inertia about its own centre). -->
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.250"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.015"/></geometry>
      <material name="grey"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
  </link>
</robot>
