<?xml version="1.0"?>
<!--
  Cart-pole: a cart on a rail (prismatic joint along world x) carrying a pole on a
  revolute joint (axis along world y), in the style of the public cart-pole URDFs (Drake's
  examples/multibody/cart_pole, the classic control benchmark of Barto, Sutton and
  Anderson 1983 as in OpenAI Gym). Written for mbctl; not a copy of any of them.

  Parameters (the classic benchmark's): cart 1.0 kg, pole 0.1 kg, a uniform rod 1.0 m long
  (its centre of mass 0.5 m from the pivot, Ic = m L^2 / 12 = 0.00833 kg m^2), the force
  on the cart limited to 10 N, the rail to +-2.4 m.

  At q = 0 the pole hangs straight down (-z) below the cart (a gantry crane); the upright
  equilibrium is q = (0, pi). Which equilibrium is studied is the sidecar's choice:
    cartpole.toml          cart driven, pole passive, hanging
    cartpole_upright.toml  cart driven, pole passive, upright
  (cartpole_upright.urdf is a link to this file: it finds its own sidecar beside the link.)
  The cart coordinate is in m and its force in N; the pole's in rad and N m.
-->
<robot name="cartpole">
  <link name="world"/>

  <link name="rail">
    <visual>
      <geometry><box size="4.8 0.04 0.04"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
    </visual>
  </link>

  <joint name="rail_weld" type="fixed">
    <parent link="world"/>
    <child link="rail"/>
    <origin xyz="0 0 1.5" rpy="0 0 0"/>
  </joint>

  <link name="cart">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0033" ixy="0" ixz="0" iyy="0.0083" iyz="0" izz="0.0083"/>
    </inertial>
    <visual>
      <geometry><box size="0.3 0.2 0.1"/></geometry>
      <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="cart_slider" type="prismatic">
    <parent link="rail"/>
    <child link="cart"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.4" upper="2.4" effort="10" velocity="5"/>
  </joint>

  <link name="pole">
    <inertial>
      <origin xyz="0 0 -0.5" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.00833" ixy="0" ixz="0" iyy="0.00833" iyz="0" izz="0.00001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.5" rpy="0 0 0"/>
      <geometry><cylinder length="1.0" radius="0.01"/></geometry>
      <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>
    </visual>
  </link>

  <joint name="pole_pivot" type="revolute">
    <parent link="cart"/>
    <child link="pole"/>
    <origin xyz="0 0.12 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="0" velocity="20"/>
  </joint>

  <link name="tip"/>

  <joint name="tip_joint" type="fixed">
    <parent link="pole"/>
    <child link="tip"/>
    <origin xyz="0 0 -1.0" rpy="0 0 0"/>
  </joint>
</robot>
