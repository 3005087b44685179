<?xml version="1.0"?>
<robot name="chain16">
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
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_8" type="revolute">
    <parent link="link7"/>
    <child link="link8"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link8">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_9" type="revolute">
    <parent link="link8"/>
    <child link="link9"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link9">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_10" type="revolute">
    <parent link="link9"/>
    <child link="link10"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link10">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_11" type="revolute">
    <parent link="link10"/>
    <child link="link11"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link11">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_12" type="revolute">
    <parent link="link11"/>
    <child link="link12"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link12">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_13" type="revolute">
    <parent link="link12"/>
    <child link="link13"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link13">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_14" type="revolute">
    <parent link="link13"/>
    <child link="link14"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link14">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_15" type="revolute">
    <parent link="link14"/>
    <child link="link15"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link15">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="joint_16" type="revolute">
    <parent link="link15"/>
    <child link="link16"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>
  </joint>
  <link name="link16">
    <inertial>
      <origin xyz="0 0.01015625 0" rpy="0 0 0"/>
      <mass value="0.0044375"/>
      <inertia ixx="1.5257517496744792e-07" ixy="0" ixz="0" iyy="0" iyz="0" izz="1.5257517496744792e-07"/>
    </inertial>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link16"/>
    <child link="tip"/>
    <origin xyz="0 0.0203125 0" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
