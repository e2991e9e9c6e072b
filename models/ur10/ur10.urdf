<?xml version="1.0"?>
<!-- UR10 (CB3) built by hmlfd from the published DH table:
     d1 0.1273, a2 -0.612, a3 -0.5723, d4 0.163941, d5 0.1157, d6 0.0922,
     alpha [pi/2, 0, 0, pi/2, -pi/2, 0]; link masses 7.1, 12.7, 4.27, 2.0, 2.0, 0.365 kg;
     speed limits 120 deg/s (base, shoulder) and 180 deg/s (elbow, wrists);
     torque limits 330, 330, 150, 56, 56, 56 Nm.
     Link i frame = DH frame i-1 rotated by theta_i, so joint i+1 sits at (a_i, 0, d_i) with
     roll alpha_i, and tool0 is DH frame 6 (the flange). Geometry is primitive: cylinders along
     each link, sized like the real arm. Only the wrist links collide (the arm never needs to).
     base_link carries no inertia: it is welded to the table, and KDL (trac-IK) rejects a root
     link with one. -->
<robot name="ur10">
  <material name="ur_blue"><color rgba="0.25 0.45 0.7 1"/></material>
  <material name="ur_grey"><color rgba="0.75 0.75 0.78 1"/></material>
  <link name="base_link">
    <visual><origin xyz="0 0 0.04"/><geometry><cylinder radius="0.08" length="0.08"/></geometry><material name="ur_grey"/></visual>
  </link>
  <link name="shoulder_link">
    <inertial><origin xyz="0.000000 0 0.063650"/><mass value="7.1"/><inertia ixx="0.0159781" ixy="0" ixz="0" iyy="0.0159781" iyz="0" izz="0.01278"/></inertial>
    <visual><origin xyz="0.000000 0 0.063650" rpy="0 0.000000 0"/><geometry><cylinder radius="0.0600" length="0.127300"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0750" length="0.1650"/></geometry><material name="ur_blue"/></visual>
  </link>
  <link name="upper_arm_link">
    <inertial><origin xyz="-0.306000 0 0.000000"/><mass value="12.7"/><inertia ixx="0.0146304" ixy="0" ixz="0" iyy="0.403708" iyz="0" izz="0.403708"/></inertial>
    <visual><origin xyz="-0.306000 0 0.000000" rpy="0 1.570796 0"/><geometry><cylinder radius="0.0480" length="0.480000"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0600" length="0.1320"/></geometry><material name="ur_blue"/></visual>
  </link>
  <link name="forearm_link">
    <inertial><origin xyz="-0.286150 0 0.000000"/><mass value="4.27"/><inertia ixx="0.003416" ixy="0" ixz="0" iyy="0.118253" iyz="0" izz="0.118253"/></inertial>
    <visual><origin xyz="-0.286150 0 0.000000" rpy="0 1.570796 0"/><geometry><cylinder radius="0.0400" length="0.462300"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0500" length="0.1100"/></geometry><material name="ur_blue"/></visual>
  </link>
  <link name="wrist_1_link">
    <inertial><origin xyz="0.000000 0 0.081971"/><mass value="2"/><inertia ixx="0.00512744" ixy="0" ixz="0" iyy="0.00512744" iyz="0" izz="0.001296"/></inertial>
    <visual><origin xyz="0.000000 0 0.081971" rpy="0 0.000000 0"/><geometry><cylinder radius="0.0360" length="0.163941"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry><material name="ur_blue"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry></collision>
  </link>
  <link name="wrist_2_link">
    <inertial><origin xyz="0.000000 0 0.057850"/><mass value="2"/><inertia ixx="0.00287908" ixy="0" ixz="0" iyy="0.00287908" iyz="0" izz="0.001296"/></inertial>
    <visual><origin xyz="0.000000 0 0.057850" rpy="0 0.000000 0"/><geometry><cylinder radius="0.0360" length="0.115700"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry><material name="ur_blue"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry></collision>
  </link>
  <link name="wrist_3_link">
    <inertial><origin xyz="0.000000 0 0.046100"/><mass value="0.365"/><inertia ixx="0.000376827" ixy="0" ixz="0" iyy="0.000376827" iyz="0" izz="0.00023652"/></inertial>
    <visual><origin xyz="0.000000 0 0.046100" rpy="0 0.000000 0"/><geometry><cylinder radius="0.0360" length="0.092200"/></geometry><material name="ur_grey"/></visual>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry><material name="ur_blue"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.0450" length="0.0990"/></geometry></collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0.000000 0.000000 0.000000" rpy="0.000000000000 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="2.0944" effort="330"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="shoulder_pan_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="shoulder_pan_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="shoulder_pan_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0.000000 0.000000 0.127300" rpy="1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="2.0944" effort="330"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="shoulder_lift_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="shoulder_lift_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="shoulder_lift_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="-0.612000 0.000000 0.000000" rpy="0.000000000000 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141593" upper="3.141593" velocity="3.1416" effort="150"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="elbow_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="elbow_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="elbow_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.572300 0.000000 0.000000" rpy="0.000000000000 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="3.1416" effort="56"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="wrist_1_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="wrist_1_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="wrist_1_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0.000000 0.000000 0.163941" rpy="1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="3.1416" effort="56"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="wrist_2_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="wrist_2_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="wrist_2_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0.000000 0.000000 0.115700" rpy="-1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="3.1416" effort="56"/>
    <dynamics damping="0.5"/>
  </joint>
  <transmission name="wrist_3_transmission"><type>transmission_interface/SimpleTransmission</type><joint name="wrist_3_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="wrist_3_motor"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <link name="tool0"/>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="tool0"/>
    <origin xyz="0 0 0.092200" rpy="0 0 0"/>
  </joint>
</robot>
