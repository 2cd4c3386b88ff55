<?xml version="1.0"?>
<!--
  SO-101 arm (5 revolute joints + a gripper), written for armd.

  Joint origins, axes and limits follow the published SO-101 description
  (LeRobot / TheRobotStudio); the geometry is simple shapes and the inertias
  are estimates, not the CAD model. The gripper joint's origin is approximate.
  Every joint turns about its own z axis.
-->
<robot name="so101">
  <link name="base_link">
    <inertial><origin xyz="0.02 0 0.03"/><mass value="0.15"/>
      <inertia ixx="1.4e-4" ixy="0" ixz="0" iyy="1.4e-4" iyz="0" izz="1.7e-4"/></inertial>
    <visual><origin xyz="0.02 0 0.03"/><geometry><cylinder radius="0.045" length="0.06"/></geometry></visual>
  </link>

  <joint name="shoulder_pan" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0.0388353 0 0.0624" rpy="3.14159265 0 -3.14159265"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.91986" upper="1.91986" effort="3" velocity="6"/>
  </joint>
  <link name="shoulder_link">
    <inertial><origin xyz="-0.03 -0.01 -0.03"/><mass value="0.1"/>
      <inertia ixx="5e-5" ixy="0" ixz="0" iyy="5e-5" iyz="0" izz="5e-5"/></inertial>
    <visual><origin xyz="-0.015 -0.01 -0.03"/><geometry><box size="0.05 0.04 0.05"/></geometry></visual>
  </link>

  <joint name="shoulder_lift" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="-0.0303992 -0.0182778 -0.0542" rpy="-1.57079633 -1.57079633 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.74533" upper="1.74533" effort="3" velocity="6"/>
  </joint>
  <link name="upper_arm_link">
    <inertial><origin xyz="-0.056 -0.014 0"/><mass value="0.1"/>
      <inertia ixx="2e-5" ixy="0" ixz="0" iyy="1.2e-4" iyz="0" izz="1.2e-4"/></inertial>
    <visual><origin xyz="-0.056 -0.014 0"/><geometry><box size="0.12 0.03 0.035"/></geometry></visual>
  </link>

  <joint name="elbow_flex" type="revolute">
    <parent link="upper_arm_link"/><child link="lower_arm_link"/>
    <origin xyz="-0.11257 -0.028 0" rpy="0 0 1.57079633"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.69" upper="1.69" effort="3" velocity="6"/>
  </joint>
  <link name="lower_arm_link">
    <inertial><origin xyz="-0.067 0.003 0"/><mass value="0.1"/>
      <inertia ixx="2e-5" ixy="0" ixz="0" iyy="1.5e-4" iyz="0" izz="1.5e-4"/></inertial>
    <visual><origin xyz="-0.067 0.003 0"/><geometry><box size="0.135 0.03 0.03"/></geometry></visual>
  </link>

  <joint name="wrist_flex" type="revolute">
    <parent link="lower_arm_link"/><child link="wrist_link"/>
    <origin xyz="-0.1349 0.0052 0" rpy="0 0 -1.57079633"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.65806" upper="1.65806" effort="3" velocity="6"/>
  </joint>
  <link name="wrist_link">
    <inertial><origin xyz="0 -0.03 0.01"/><mass value="0.07"/>
      <inertia ixx="2e-5" ixy="0" ixz="0" iyy="2e-5" iyz="0" izz="2e-5"/></inertial>
    <visual><origin xyz="0 -0.03 0.01"/><geometry><box size="0.03 0.06 0.03"/></geometry></visual>
  </link>

  <joint name="wrist_roll" type="revolute">
    <parent link="wrist_link"/><child link="gripper_link"/>
    <origin xyz="0 -0.0611 0.0181" rpy="1.57079633 0.0486795 3.14159265"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.74385" upper="2.84121" effort="3" velocity="6"/>
  </joint>
  <link name="gripper_link">
    <inertial><origin xyz="-0.008 0 -0.045"/><mass value="0.08"/>
      <inertia ixx="3e-5" ixy="0" ixz="0" iyy="3e-5" iyz="0" izz="1e-5"/></inertial>
    <visual><origin xyz="-0.008 0 -0.045"/><geometry><box size="0.03 0.035 0.09"/></geometry></visual>
  </link>

  <joint name="gripper" type="revolute">
    <parent link="gripper_link"/><child link="moving_jaw_link"/>
    <origin xyz="0.0202 0.0188 -0.0234" rpy="1.57079633 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.1745" upper="1.7453" effort="3" velocity="6"/>
  </joint>
  <link name="moving_jaw_link">
    <inertial><origin xyz="0 -0.03 0"/><mass value="0.02"/>
      <inertia ixx="5e-6" ixy="0" ixz="0" iyy="5e-6" iyz="0" izz="5e-6"/></inertial>
    <visual><origin xyz="0 -0.03 0"/><geometry><box size="0.01 0.06 0.02"/></geometry></visual>
  </link>

  <joint name="gripper_frame_joint" type="fixed">
    <parent link="gripper_link"/><child link="gripper_frame_link"/>
    <origin xyz="-0.0079 -0.000218121 -0.0981274" rpy="0 3.14159265 0"/>
  </joint>
  <link name="gripper_frame_link"/>
</robot>
