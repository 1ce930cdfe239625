<?xml version="1.0"?>
<!-- ur5e.urdf: project-owned UR5e for suction-serl (pybullet).
  Kinematics: official UR5e DH parameters (UniversalRobots/Universal_Robots_ROS2_Description ur5e default_kinematics.yaml):
  d1=0.1625 a2=-0.425 a3=-0.3922 d4=0.1333 d5=0.0997 d6=0.0996 alpha=[pi/2,0,0,pi/2,-pi/2,0]; link i frame = DH frame i
  (joint i origin = the fixed Tz(d)Tx(a)Rx(alpha) of DH row i-1). Masses from physical_parameters.yaml
  (3.761 8.058 2.846 1.37 1.3 0.365 kg), inertias as solid cylinders/capsules of the listed radii
  (shoulder 0.060, upper arm 0.054, elbow 0.060, forearm 0.040, wrist 0.045 m). Limits: +-2pi (elbow +-pi), pi rad/s,
  150/150/150/28/28/28 N m. Primitive shapes only (cheap for TinyRenderer, nothing to download).
  Tool: EPick-like vacuum gripper on the flange, one 30 mm cup (lip radius 15 mm: F = dP*A = 60 kPa * 7.07e-4 m^2 = 42 N),
  TCP link "tcp" at the cup lip centre, 0.100 m from the flange, +z = approach axis. Two D405-like cameras "cam1"/"cam2"
  at y = +-0.1025 m (0.205 m apart), 0.085 m behind the lip, turned +-31 deg about tool x towards the axis
  (voxel-serl paper-time fusion geometry); camera frame x right, y down, z optical axis. -->
<robot name="ur5e_suction">
  <material name="grey"><color rgba="0.55 0.57 0.6 1"/></material>
  <material name="blue"><color rgba="0.2 0.45 0.75 1"/></material>
  <material name="dark"><color rgba="0.12 0.12 0.13 1"/></material>
  <material name="cup"><color rgba="0.35 0.35 0.38 1"/></material>
  <!-- fixed base -->
  <link name="base_link">
    <inertial><origin xyz="0 0 0.045" rpy="0 0 0"/><mass value="4.0"/><inertia ixx="0.008325" ixy="0" ixz="0" iyy="0.008325" iyz="0" izz="0.01125"/></inertial>
    <visual><origin xyz="0 0 0.045" rpy="0 0 0"/><geometry><cylinder radius="0.075" length="0.09"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.045" rpy="0 0 0"/><geometry><cylinder radius="0.075" length="0.09"/></geometry></collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="150" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="shoulder_link">
    <inertial><origin xyz="0 0 0.09" rpy="0 0 0"/><mass value="3.761"/><inertia ixx="0.41354" ixy="0" ixz="0" iyy="0.41354" iyz="0" izz="0.40677"/></inertial>
    <visual><origin xyz="0 0 0.085" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.15"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.085" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.15"/></geometry></collision>
    <visual><origin xyz="0 0 0.1625" rpy="1.570796 0 0"/><geometry><cylinder radius="0.06" length="0.14"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.1625" rpy="1.570796 0 0"/><geometry><cylinder radius="0.06" length="0.14"/></geometry></collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0 0.1625" rpy="1.570796 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="150" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="upper_arm_link">
    <inertial><origin xyz="-0.2125 0 0.138" rpy="0 0 0"/><mass value="8.058"/><inertia ixx="0.411749" ixy="0" ixz="0" iyy="0.527164" iyz="0" izz="0.527164"/></inertial>
    <visual><origin xyz="-0.2125 0 0.138" rpy="0 1.570796 0"/><geometry><capsule radius="0.054" length="0.425"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="-0.2125 0 0.138" rpy="0 1.570796 0"/><geometry><capsule radius="0.054" length="0.425"/></geometry></collision>
    <visual><origin xyz="-0.425 0 0.07" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.13"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="-0.425 0 0.07" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.13"/></geometry></collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141593" upper="3.141593" effort="150" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="forearm_link">
    <inertial><origin xyz="-0.196 0 0.007" rpy="0 0 0"/><mass value="2.846"/><inertia ixx="0.252277" ixy="0" ixz="0" iyy="0.287582" iyz="0" izz="0.287582"/></inertial>
    <visual><origin xyz="-0.1961 0 0.007" rpy="0 1.570796 0"/><geometry><capsule radius="0.04" length="0.3922"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="-0.1961 0 0.007" rpy="0 1.570796 0"/><geometry><capsule radius="0.04" length="0.3922"/></geometry></collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.3922 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 0 0.1333" rpy="0 0 0"/><mass value="1.37"/><inertia ixx="0.0623376" ixy="0" ixz="0" iyy="0.0623376" iyz="0" izz="0.0613871"/></inertial>
    <visual><origin xyz="0 0 0.07" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.13"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.07" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.13"/></geometry></collision>
    <visual><origin xyz="0 0 0.1333" rpy="1.570796 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.1333" rpy="1.570796 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry></collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 0 0.1333" rpy="1.570796 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0 0.0997" rpy="0 0 0"/><mass value="1.3"/><inertia ixx="0.0622181" ixy="0" ixz="0" iyy="0.0622181" iyz="0" izz="0.0613162"/></inertial>
    <visual><origin xyz="0 0 0.0997" rpy="1.570796 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.0997" rpy="1.570796 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry></collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0 0.0997" rpy="-1.570796 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 0.08" rpy="0 0 0"/><mass value="0.365"/><inertia ixx="0.0602334" ixy="0" ixz="0" iyy="0.0602334" iyz="0" izz="0.0603696"/></inertial>
    <visual><origin xyz="0 0 0.08" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.04"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.08" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.04"/></geometry></collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="flange"/>
    <origin xyz="0 0 0.0996" rpy="0 0 0"/>
  </joint>
  <!-- EPick-like gripper + cup + camera bracket (0.85 kg) -->
  <link name="flange">
    <inertial><origin xyz="0 0 0.04" rpy="0 0 0"/><mass value="0.85"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.0008"/></inertial>
    <visual><origin xyz="0 0 0.035" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.07"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0 0.035" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.07"/></geometry></collision>
    <visual><origin xyz="0 0 0.081" rpy="0 0 0"/><geometry><cylinder radius="0.011" length="0.022"/></geometry><material name="cup"/></visual>
    <collision><origin xyz="0 0 0.081" rpy="0 0 0"/><geometry><cylinder radius="0.011" length="0.022"/></geometry></collision>
    <visual><origin xyz="0 0 0.096" rpy="0 0 0"/><geometry><cylinder radius="0.015" length="0.008"/></geometry><material name="cup"/></visual>
    <collision><origin xyz="0 0 0.096" rpy="0 0 0"/><geometry><cylinder radius="0.015" length="0.008"/></geometry></collision>
    <visual><origin xyz="0 0 0.015" rpy="0 0 0"/><geometry><box size="0.03 0.17 0.012"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0 0.015" rpy="0 0 0"/><geometry><box size="0.03 0.17 0.012"/></geometry></collision>
  </link>
  <joint name="tcp_joint" type="fixed">
    <parent link="flange"/><child link="tcp"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
  </joint>
  <!-- TCP: cup lip centre, +z approach axis -->
  <link name="tcp">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.001"/><inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/></inertial>
  </link>
  <joint name="cam1_joint" type="fixed">
    <parent link="tcp"/><child link="cam1"/>
    <origin xyz="0 0.1025 -0.085" rpy="0.541052 0 0"/>
  </joint>
  <!-- D405-like camera -->
  <link name="cam1">
    <inertial><origin xyz="0 0 -0.01" rpy="0 0 0"/><mass value="0.06"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/></inertial>
    <visual><origin xyz="0 0 -0.0115" rpy="0 0 0"/><geometry><box size="0.042 0.042 0.023"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0 -0.0115" rpy="0 0 0"/><geometry><box size="0.042 0.042 0.023"/></geometry></collision>
  </link>
  <joint name="cam2_joint" type="fixed">
    <parent link="tcp"/><child link="cam2"/>
    <origin xyz="0 -0.1025 -0.085" rpy="-0.541052 0 0"/>
  </joint>
  <!-- D405-like camera -->
  <link name="cam2">
    <inertial><origin xyz="0 0 -0.01" rpy="0 0 0"/><mass value="0.06"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/></inertial>
    <visual><origin xyz="0 0 -0.0115" rpy="0 0 0"/><geometry><box size="0.042 0.042 0.023"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0 -0.0115" rpy="0 0 0"/><geometry><box size="0.042 0.042 0.023"/></geometry></collision>
  </link>
</robot>
