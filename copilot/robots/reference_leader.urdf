<?xml version="1.0"?>
<!--
  The reference tabletop leader of the copilot paper: three motorised revolute joints
  (base yaw, shoulder pitch, elbow pitch) move a handle; an IMU on the handle gives orientation.
  Units: metres, kilograms, radians. Reach from the shoulder axis: 0.15 + 0.15 = 0.30 m.
  At q = 0 the upper arm points up and the forearm points forward (+x): a well-conditioned pose.
  Inertias are those of thin aluminium tubes with the motor masses lumped at the joints, so that
  gravity compensation (RNEA on this file) has realistic numbers to work with.
-->
<robot name="copilot_reference_leader">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0012" ixy="0" ixz="0" iyy="0.0012" iyz="0" izz="0.0016"/>
    </inertial>
  </link>

  <joint name="base_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="turret"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5708" upper="1.5708" effort="2.0" velocity="6.0"/>
    <dynamics damping="0.01" friction="0.02"/>
  </joint>

  <link name="turret">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0.00012" ixy="0" ixz="0" iyy="0.00012" iyz="0" izz="0.00010"/>
    </inertial>
  </link>

  <joint name="shoulder_pitch" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.6" upper="1.4" effort="2.0" velocity="6.0"/>
    <dynamics damping="0.01" friction="0.02"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <mass value="0.12"/>
      <inertia ixx="0.000230" ixy="0" ixz="0" iyy="0.000230" iyz="0" izz="0.000010"/>
    </inertial>
  </link>

  <joint name="elbow_pitch" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.3" upper="1.3" effort="1.5" velocity="6.0"/>
    <dynamics damping="0.01" friction="0.015"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <mass value="0.10"/>
      <inertia ixx="0.000008" ixy="0" ixz="0" iyy="0.000190" iyz="0" izz="0.000190"/>
    </inertial>
  </link>

  <joint name="handle_mount" type="fixed">
    <parent link="forearm"/>
    <child link="handle"/>
    <origin xyz="0.15 0 0" rpy="0 0 0"/>
  </joint>

  <!-- The handle carries the IMU, the gripper trigger and the takeover button. -->
  <link name="handle">
    <inertial>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <mass value="0.08"/>
      <inertia ixx="0.000030" ixy="0" ixz="0" iyy="0.000030" iyz="0" izz="0.000012"/>
    </inertial>
  </link>
</robot>
