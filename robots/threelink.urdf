<?xml version="1.0"?>
<!--
  Planar three-link chain: one motor, two passive spring joints (a generalisation of
  twolink.urdf used by the test suite to check that nothing in mbctl assumes n = 2).

  Joint 1 (joint_1) is driven by a DC motor (rotor inertia in the sidecar, |tau| <= 3.2 N m).
  Joints 2 and 3 (joint_2, joint_3) are passive, with torsional springs and small viscous
  damping. Rotor inertia, springs, damping and which joints are passive live in the
  sidecar threelink.toml, because a URDF cannot express them.

  Modelling assumptions (lab-scale values, not taken from any paper):
  - The chain moves in the horizontal plane: all joint axes are along world z, so gravity
    (along -z) does no work and g(q) = 0.
  - The links are uniform slender rods along their local +y axis:
    COM at l/2, Ixx = Izz = m l^2 / 12 about the COM, Iyy = 0.
  - The payload m_tip = 0.100 kg is a point mass on the `tip` frame, at the end of link 3.
  - At q = 0 the chain points along world +y, so the controlled output is the tip's world x.

  Values: m1 = 0.050 kg, l1 = 0.150 m, m2 = 0.030 kg, l2 = 0.130 m,
          m3 = 0.020 kg, l3 = 0.120 m, m_tip = 0.100 kg.
-->
<robot name="threelink">
  <link name="base_link"/>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="3.2" velocity="50"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0 0.075 0" rpy="0 0 0"/>
      <mass value="0.050"/>
      <inertia ixx="9.375e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="9.375e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.075 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.150"/></geometry>
      <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.150 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0 0.065 0" rpy="0 0 0"/>
      <mass value="0.030"/>
      <inertia ixx="4.225e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="4.225e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.065 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.005" length="0.130"/></geometry>
      <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>
    </visual>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.130 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0 0.060 0" rpy="0 0 0"/>
      <mass value="0.020"/>
      <inertia ixx="2.4e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="2.4e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.060 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.004" length="0.120"/></geometry>
      <material name="green"><color rgba="0.2 0.7 0.3 1"/></material>
    </visual>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0.120 0" rpy="0 0 0"/>
  </joint>

  <!-- Payload: a point mass (zero rotational inertia about its own centre). -->
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.100"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.012"/></geometry>
      <material name="grey"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
  </link>
</robot>
