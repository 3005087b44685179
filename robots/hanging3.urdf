<?xml version="1.0"?>
<!--
  A three-link chain hanging under gravity (written for mbctl's tests; nobody tuned a
  controller for it). Joint axes are along world x, the links hang along -z, and gravity
  (-z) pulls the chain back to q = 0, hanging straight down. Joint 1 is driven; joints 2 and
  3 are passive, with weak torsional springs (sidecar). The URDF gives no joint limits
  (lower = upper = 0), so divergence is caught by mbctl's own travel bound.
  The links are uniform slender rods; the payload is a point mass at the tip.
  Values: m = 0.08, 0.05, 0.04 kg, l = 0.20, 0.15, 0.12 m, m_tip = 0.05 kg.
  The controlled output is the tip's world y (sideways).
-->
<robot name="hanging3">
  <link name="base_link"/>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0" effort="2" velocity="0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <mass value="0.08"/>
      <inertia ixx="0.000266667" ixy="0" ixz="0" iyy="0.000266667" iyz="0" izz="1e-9"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.006" length="0.2"/></geometry>
      <material name="c1"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 -0.2" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0" effort="0" velocity="0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 -0.075" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="9.375e-05" ixy="0" ixz="0" iyy="9.375e-05" iyz="0" izz="1e-9"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.006" length="0.15"/></geometry>
      <material name="c2"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 -0.15" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0" effort="0" velocity="0"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 -0.06" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="4.8e-05" ixy="0" ixz="0" iyy="4.8e-05" iyz="0" izz="1e-9"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.06" rpy="0 0 0"/>
      <geometry><cylinder radius="0.006" length="0.12"/></geometry>
      <material name="c3"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/>
    </inertial>
  </link>
</robot>
