<?xml version="1.0"?>
<!--
  arm6_dm: a small six-axis arm for the CAN profiles, NOT a real product. It is the UR5 of ur5.urdf
  (same kinematic structure, frames and joint names) scaled to a desktop arm driven by Damiao MIT
  actuators: every length x0.4 (reach 0.33 m), every link mass x0.15 (2.56 kg in all), so every
  rotational inertia x0.15*0.4^2 = x0.024. Gravity at the shoulder is then about 3 N m, which a
  DM-J4340 (28 N m, 8 rad/s) carries with a wide margin; the wrists have DM-J4310s (10 N m, 30 rad/s).
  Limits: position +-3.0 rad (inside the motors' +-12.5 rad encoding), velocity and effort as above.
  Generated once from ur5.urdf by scaling; see that file for the published UR5 parameters.
-->
<robot name="arm6_dm">
  <link name="base_link" />
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link" />
    <child link="shoulder_link" />
    <origin xyz="0.0 0.0 0.0356636" rpy="0.0 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="8" effort="28" />
  </joint>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0.0 -0.000772 -0.010244" rpy="0 0 0" />
      <mass value="0.555" />
      <inertia ixx="0.00024642" ixy="0.0" ixz="0.0" iyy="0.00015984" iyz="0.0" izz="0.00024642" />
    </inertial>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link" />
    <child link="upper_arm_link" />
    <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="8" effort="28" />
  </joint>
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.085 0.0 0.045344" rpy="0 0 0" />
      <mass value="1.25895" />
      <inertia ixx="0.0003625776" ixy="0.0" ixz="0.0" iyy="0.00321326005" iyz="0.0" izz="0.00321326005" />
    </inertial>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link" />
    <child link="forearm_link" />
    <origin xyz="-0.17 0.0 0.0" rpy="0.0 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="8" effort="28" />
  </joint>
  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.0969 0.0 0.0106" rpy="0 0 0" />
      <mass value="0.3495" />
      <inertia ixx="0.000100656" ixy="0.0" ixz="0.0" iyy="0.00076731589125" iyz="0.0" izz="0.00076731589125" />
    </inertial>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link" />
    <child link="wrist_1_link" />
    <origin xyz="-0.1569 0.0 0.04366" rpy="0.0 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="30" effort="10" />
  </joint>
  <link name="wrist_1_link">
    <inertial>
      <origin xyz="0.0 -0.006536 -0.00072" rpy="0 0 0" />
      <mass value="0.18285" />
      <inertia ixx="4.68096e-05" ixy="0.0" ixz="0.0" iyy="2.34048e-05" iyz="0.0" izz="4.68096e-05" />
    </inertial>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link" />
    <child link="wrist_2_link" />
    <origin xyz="0.0 -0.03786 0.0" rpy="1.5707963267948966 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="30" effort="10" />
  </joint>
  <link name="wrist_2_link">
    <inertial>
      <origin xyz="0.0 0.006536 -0.00072" rpy="0 0 0" />
      <mass value="0.18285" />
      <inertia ixx="4.68096e-05" ixy="0.0" ixz="0.0" iyy="2.34048e-05" iyz="0.0" izz="4.68096e-05" />
    </inertial>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link" />
    <child link="wrist_3_link" />
    <origin xyz="0.0 0.03292 0.0" rpy="-1.5707963267948966 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.0" upper="3.0" velocity="30" effort="10" />
  </joint>
  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0.0 0.0 -0.0004636" rpy="0 0 0" />
      <mass value="0.028185" />
      <inertia ixx="2.40512e-06" ixy="0.0" ixz="0.0" iyy="2.40512e-06" iyz="0.0" izz="3.60768e-06" />
    </inertial>
  </link>
  <joint name="tool0_fixed_joint" type="fixed">
    <parent link="wrist_3_link" />
    <child link="tool0" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0 0" />
  </joint>
  <link name="tool0" />
</robot>
