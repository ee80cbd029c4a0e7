<?xml version="1.0"?>
<!-- A 4-joint spatial arm for torchpref's Arm task (written for torchpref).
     Base yaw about z, then three pitch joints about y; the links point up (+z) at q = 0.
     Lengths: column 0.25 m, upper arm 0.375 m, forearm 0.375 m, hand 0.25 m (reach 1.0 m).
     The lengths are exact in float32 on purpose: pytorch-kinematics parses URDF origins as
     float32, so other values would carry ~1e-8 m rounding into a float64 chain. -->
<robot name="torchpref_arm">
  <link name="base">
    <visual><origin xyz="0 0 0.125"/><geometry><cylinder radius="0.05" length="0.25"/></geometry></visual>
  </link>
  <link name="turret"/>
  <link name="upper_arm">
    <visual><origin xyz="0 0 0.1875"/><geometry><cylinder radius="0.03" length="0.375"/></geometry></visual>
  </link>
  <link name="forearm">
    <visual><origin xyz="0 0 0.1875"/><geometry><cylinder radius="0.025" length="0.375"/></geometry></visual>
  </link>
  <link name="hand">
    <visual><origin xyz="0 0 0.125"/><geometry><cylinder radius="0.02" length="0.25"/></geometry></visual>
  </link>
  <link name="tip"/>

  <joint name="yaw" type="revolute">
    <parent link="base"/><child link="turret"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5708" upper="1.5708" effort="10" velocity="3"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="turret"/><child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="10" velocity="3"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/><child link="forearm"/>
    <origin xyz="0 0 0.375" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="10" velocity="3"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="forearm"/><child link="hand"/>
    <origin xyz="0 0 0.375" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="10" velocity="3"/>
  </joint>
  <joint name="tip" type="fixed">
    <parent link="hand"/><child link="tip"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/>
  </joint>
</robot>
