<?xml version="1.0"?>
<!--
  A planar four-link chain in the horizontal plane (written for mbctl's tests; nobody tuned
  a controller for it). Joint 1 is driven; joints 2, 3 and 4 are passive with torsional
  springs (sidecar). Axes along world z, so gravity does no work. Uniform slender rods; the
  payload is a point mass at the tip. At q = 0 the chain points along +y; the output is
  the tip's world x.
  Values: m = 0.06, 0.04, 0.03, 0.02 kg, l = 0.12, 0.11, 0.10, 0.09 m, m_tip = 0.08 kg.
-->
<robot name="fourlink">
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
      <origin xyz="0 0.06 0" rpy="0 0 0"/>
      <mass value="0.06"/>
      <inertia ixx="7.2e-05" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="7.2e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.06 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.12"/></geometry>
      <material name="c1"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.12 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0.055 0" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="4.03333e-05" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="4.03333e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.055 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.11"/></geometry>
      <material name="c2"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.11 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.05 0" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="2.5e-05" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="2.5e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.1"/></geometry>
      <material name="c3"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0.1 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0.045 0" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="1.35e-05" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1.35e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.045 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.006" length="0.09"/></geometry>
      <material name="c4"><color rgba="0.3 0.5 0.8 1"/></material>
    </visual>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link4"/>
    <child link="tip"/>
    <origin xyz="0 0.09 0" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.08"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/>
    </inertial>
  </link>
</robot>
