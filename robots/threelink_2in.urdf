<?xml version="1.0"?>
<!--
  A planar three-link arm with two actuators (MIMO): joints 1 and 2 are driven, joint 3 is
  passive with a torsional spring. The two controlled outputs are the tip's world x and y.
  Springs, rotor inertia and which joints are passive live in threelink_2in.toml.

  Modelling assumptions (lab-scale values, no paper behind them):
  - Horizontal plane: joint axes along world z, so gravity (along -z) does no work.
  - Uniform slender rods along local +y: COM at l/2, Ixx = Izz = m l^2 / 12, Iyy = 0.
  - A point-mass payload of 0.100 kg on the `tip` frame at the end of link 3.
  - At q = 0 the arm points along +y. That pose is singular for the tip's y, so the
    sidecar linearises about a bent elbow.

  Values: l = 0.15, 0.15, 0.10 m; m = 0.050, 0.040, 0.020 kg.
-->
<robot name="threelink_2in">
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
      <geometry><cylinder radius="0.006" length="0.15"/></geometry>
      <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.15 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="3.2" velocity="50"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0.075 0" rpy="0 0 0"/>
      <mass value="0.040"/>
      <inertia ixx="7.5e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="7.5e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.075 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.005" length="0.15"/></geometry>
      <material name="green"><color rgba="0.2 0.7 0.3 1"/></material>
    </visual>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.15 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.05 0" rpy="0 0 0"/>
      <mass value="0.020"/>
      <inertia ixx="1.6666666666666667e-05" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.6666666666666667e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0.05 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.004" length="0.10"/></geometry>
      <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>
    </visual>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0.10 0" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.100"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
