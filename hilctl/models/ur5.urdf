<?xml version="1.0"?>
<!--
  Mesh-free kinematic/dynamic model of the Universal Robots UR5 (CB-series).

  Source: Universal Robots, "DH parameters for calculations of kinematics and
  dynamics" (standard DH, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)):
    d     = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823] m
    a     = [0, -0.425, -0.39225, 0, 0, 0] m
    alpha = [pi/2, 0, 0, pi/2, -pi/2, 0] rad
    mass  = [3.7, 8.393, 2.33, 1.219, 1.219, 0.1879] kg   (total 17.0489 kg)
    centre of mass of link i, expressed in DH frame i (after T_i):
      1: [0, -0.02561, 0.00193]   2: [0.2125, 0, 0.11336]  3: [0.15, 0, 0.0265]
      4: [0, -0.0018, 0.01634]    5: [0, 0.0018, 0.01634]  6: [0, 0, -0.001159] m

  Frame construction (URDF joint angle == DH theta_i, zero offset):
    joint i origin (in link i-1 frame) = Tx(a_{i-1}) Rx(alpha_{i-1}) Tz(d_i),
    with a_0 = alpha_0 = 0, and every joint rotates about its own z axis.
    Hence the URDF frame of link i is DH frame i *before* Tx(a_i) Rx(alpha_i),
    i.e. DH frame i = link_i * Tx(a_i) Rx(alpha_i).  The published COMs were
    converted to link frames as  c_link = [a_i, 0, 0] + Rx(alpha_i) c_DH.
    tool0 = wrist_3_link * Tx(a_6) Rx(alpha_6) (= identity) = DH frame 6 (flange).

  Rotational inertia: UR does not publish inertia tensors for the UR5.  Each
  link's inertia about its COM is approximated by a uniform solid cylinder of
  the link's mass (I_axis = m r^2 / 2, I_perp = m (3 r^2 + L^2) / 12).  The
  cylinder axis is chosen in DH frame i (motor housings coaxial with the next
  joint axis z_i; arm tubes along their length x_i), then rotated into the
  URDF link frame by Rx(alpha_i) (I_link = Rx I_DH Rx^T; stays diagonal):
    shoulder_link   r = 0.06 m, L = 0.15 m,    axis z_1 (joint 2 axis) = link y
    upper_arm_link  r = 0.06 m, L = 0.425 m,   axis x_2 (along a_2)    = link x
    forearm_link    r = 0.06 m, L = 0.39225 m, axis x_3 (along a_3)    = link x
    wrist_1_link    r = 0.04 m, L = 0.12 m,    axis z_4 (joint 5 axis) = link y
    wrist_2_link    r = 0.04 m, L = 0.12 m,    axis z_5 (joint 6 axis) = link y
    wrist_3_link    r = 0.04 m, L = 0.04 m,    axis z_6 (flange disc)  = link z

  Limits: position +-2 pi rad, velocity 3.15 rad/s on all joints,
          effort [150, 150, 150, 28, 28, 28] N m.
  No visual/collision geometry.
-->
<robot name="ur5">
  <link name="base_link"/>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0.0 0.0 0.089159" rpy="0.0 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="150"/>
  </joint>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0.0 -0.00193 -0.02561" rpy="0 0 0"/>
      <mass value="3.7"/>
      <inertia ixx="0.010267499999999999" ixy="0" ixz="0" iyy="0.00666" iyz="0" izz="0.010267499999999999"/>
    </inertial>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="150"/>
  </joint>
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.2125 0.0 0.11336" rpy="0 0 0"/>
      <mass value="8.393"/>
      <inertia ixx="0.0151074" ixy="0" ixz="0" iyy="0.13388583541666668" iyz="0" izz="0.13388583541666668"/>
    </inertial>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0.0 0.0" rpy="0.0 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="150"/>
  </joint>
  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.24225 0.0 0.0265" rpy="0 0 0"/>
      <mass value="2.33"/>
      <inertia ixx="0.004194" ixy="0" ixz="0" iyy="0.03197149546875" iyz="0" izz="0.03197149546875"/>
    </inertial>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.39225 0.0 0.10915" rpy="0.0 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="28"/>
  </joint>
  <link name="wrist_1_link">
    <inertial>
      <origin xyz="0.0 -0.01634 -0.0018" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.0019504" ixy="0" ixz="0" iyy="0.0009752000000000001" iyz="0" izz="0.0019504"/>
    </inertial>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0.0 -0.09465 0.0" rpy="1.5707963267948966 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="28"/>
  </joint>
  <link name="wrist_2_link">
    <inertial>
      <origin xyz="0.0 0.01634 -0.0018" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.0019504" ixy="0" ixz="0" iyy="0.0009752000000000001" iyz="0" izz="0.0019504"/>
    </inertial>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0.0 0.0823 0.0" rpy="-1.5707963267948966 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.15" effort="28"/>
  </joint>
  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0.0 0.0 -0.001159" rpy="0 0 0"/>
      <mass value="0.1879"/>
      <inertia ixx="0.00010021333333333332" ixy="0" ixz="0" iyy="0.00010021333333333332" iyz="0" izz="0.00015032"/>
    </inertial>
  </link>
  <joint name="tool0_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0.0 0 0" rpy="0.0 0 0"/>
  </joint>
  <link name="tool0"/>
</robot>
