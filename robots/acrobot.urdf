<?xml version="1.0"?>
<!--
  Acrobot / pendubot: a double pendulum in a vertical plane, in the style of the public
  acrobot URDFs (Drake's examples/acrobot, after Spong, "The swing up control problem for
  the Acrobot", IEEE Control Systems 1995). Written for mbctl; not a copy of any of them.

  Parameters (Spong's): m1 = m2 = 1 kg, l1 = 1 m, l2 = 2 m, lc1 = 0.5 m, lc2 = 1 m,
  Ic1 = 0.083 kg m^2, Ic2 = 0.33 kg m^2 about the centres of mass, viscous damping
  0.1 N m s/rad on both joints (<dynamics damping>).

  Both joint axes are along world y; at q = 0 the links hang straight down (-z). The
  upright equilibrium is q = (pi, 0). Which joint is driven is the sidecar's choice:
    acrobot.toml           elbow driven, shoulder passive, hanging   (acrobot)
    acrobot_upright.toml   elbow driven, shoulder passive, upright
    pendubot.toml          shoulder driven, elbow passive, hanging   (pendubot)
    pendubot_upright.toml  shoulder driven, elbow passive, upright
  (acrobot_upright.urdf, pendubot.urdf and pendubot_upright.urdf are links to this file:
  each finds its own sidecar beside the link.)
-->
<robot name="acrobot">
  <link name="world"/>

  <link name="base_link">
    <visual>
      <geometry><box size="0.2 0.2 0.2"/></geometry>
      <material name="green"><color rgba="0 1 0 1"/></material>
    </visual>
  </link>

  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 2" rpy="0 0 0"/>
  </joint>

  <link name="upper_link">
    <inertial>
      <origin xyz="0 0 -0.5" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.083" ixy="0" ixz="0" iyy="0.083" iyz="0" izz="0.0001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.5" rpy="0 0 0"/>
      <geometry><cylinder length="1.1" radius="0.05"/></geometry>
      <material name="red"><color rgba="1 0 0 1"/></material>
    </visual>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="base_link"/>
    <child link="upper_link"/>
    <origin xyz="0 0.15 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="20" velocity="20"/>
    <dynamics damping="0.1"/>
  </joint>

  <link name="lower_link">
    <inertial>
      <origin xyz="0 0 -1" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.33" ixy="0" ixz="0" iyy="0.33" iyz="0" izz="0.0001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -1" rpy="0 0 0"/>
      <geometry><cylinder length="2.1" radius="0.05"/></geometry>
      <material name="blue"><color rgba="0 0 1 1"/></material>
    </visual>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_link"/>
    <child link="lower_link"/>
    <origin xyz="0 0.1 -1" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="20" velocity="20"/>
    <dynamics damping="0.1"/>
  </joint>

  <link name="tip"/>

  <joint name="tip_joint" type="fixed">
    <parent link="lower_link"/>
    <child link="tip"/>
    <origin xyz="0 0 -2" rpy="0 0 0"/>
  </joint>
</robot>
