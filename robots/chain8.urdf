<?xml version="1.0"?>
<robot name="chain8">
  <link name="base_link"/>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0.0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="3.2" velocity="50"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="joint_8" type="revolute">
    <parent link="link7"/>
    <child link="link8"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link8">
    <inertial>
      <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
      <mass value="0.008875"/>
      <inertia ixx="1.2206013997395833e-06" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.2206013997395833e-06"/>
    </inertial>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link8"/>
    <child link="tip"/>
    <origin xyz="0 0.040625 0" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
