<?xml version="1.0"?>
<!-- Crazyflie 2.x (X layout), written from the published figures: see
     visdyn_bridge/sim/quadrotor.py (cf2x_urdf_text) and docs/sim.md. -->
<robot name="cf2x">
  <material name="body"><color rgba="0.15 0.15 0.17 1"/></material>
  <material name="front"><color rgba="0.85 0.1 0.1 1"/></material>
  <material name="rear"><color rgba="0.1 0.1 0.1 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.027"/>
      <inertia ixx="1.4e-05" ixy="0" ixz="0" iyy="1.4e-05" iyz="0" izz="2.17e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.03 0.012"/></geometry>
      <material name="body"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0.785398"/>
      <geometry><box size="0.0894 0.006 0.004"/></geometry>
      <material name="body"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 -0.785398"/>
      <geometry><box size="0.0894 0.006 0.004"/></geometry>
      <material name="body"/>
    </visual>
    <visual>
      <origin xyz="0.028 -0.028 0.008" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231348" length="0.002"/></geometry>
      <material name="front"/>
    </visual>
    <visual>
      <origin xyz="-0.028 -0.028 0.008" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231348" length="0.002"/></geometry>
      <material name="rear"/>
    </visual>
    <visual>
      <origin xyz="-0.028 0.028 0.008" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231348" length="0.002"/></geometry>
      <material name="rear"/>
    </visual>
    <visual>
      <origin xyz="0.028 0.028 0.008" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231348" length="0.002"/></geometry>
      <material name="front"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.025"/></geometry>
    </collision>
  </link>
</robot>
