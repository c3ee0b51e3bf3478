<?xml version="1.0"?>
<!--
  gantry6: a 6-DOF Cartesian gantry with a 3-revolute wrist, Afma6-like, written for vsplan.

  Kinematics (world z up, base frame = world frame when the base is placed at the origin):
    x, y, z  : prismatic along the base x, y, z axes. The wrist centre is at (q_x, q_y, 0.9 + q_z) m.
    wrist_1  : revolute about the base x axis (horizontal).
    wrist_2  : revolute about the (rotated) y axis.
    wrist_3  : revolute about the flange z axis; its joint frame is flipped by pi about x, so that at
               q = 0 the flange z axis (the tool / camera axis) points straight down (-z world).
    flange   : fixed, 0.08 m along the flange z axis from the wrist centre.
  Flange orientation: wRe = Rx(q4) Ry(q5) Rx(pi) Rz(q6). The wrist is singular only when the flange z
  axis is parallel to the wrist_1 axis (q5 = +-90 deg: camera looking horizontally along +-x); looking
  straight down (q5 = 0) is far from it.
  Links carry no visual geometry: the robot never occludes or appears in the rendered images.
  Inertial frames coincide with the link frames.
-->
<robot name="gantry6">
  <link name="base_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  </link>
  <link name="x_carriage">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="y_carriage">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="z_carriage">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.5"/><inertia ixx="0.005" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.005"/></inertial>
  </link>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.5"/><inertia ixx="0.005" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.005"/></inertial>
  </link>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.3"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.003"/></inertial>
  </link>
  <link name="flange">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>

  <joint name="x" type="prismatic">
    <parent link="base_link"/><child link="x_carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.8" upper="0.8" velocity="0.5" effort="1000"/>
  </joint>
  <joint name="y" type="prismatic">
    <parent link="x_carriage"/><child link="y_carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.8" upper="0.8" velocity="0.5" effort="1000"/>
  </joint>
  <joint name="z" type="prismatic">
    <parent link="y_carriage"/><child link="z_carriage"/>
    <origin xyz="0 0 0.9" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.7" upper="0.4" velocity="0.5" effort="1000"/>
  </joint>
  <joint name="wrist_1" type="revolute">
    <parent link="z_carriage"/><child link="wrist_1_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-4.71238898" upper="4.71238898" velocity="2.0" effort="100"/>
  </joint>
  <joint name="wrist_2" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.35619449" upper="2.35619449" velocity="2.0" effort="100"/>
  </joint>
  <joint name="wrist_3" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0 0" rpy="3.14159265358979 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4.71238898" upper="4.71238898" velocity="2.0" effort="100"/>
  </joint>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="flange"/>
    <origin xyz="0 0 0.08" rpy="0 0 0"/>
  </joint>
</robot>
