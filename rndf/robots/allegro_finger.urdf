<?xml version="1.0"?>
<robot name="allegro_finger">
  <link name="finger_base" />
  <link name="link_0.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0164" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.0082" />
    </collision>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.01666658333e-06" ixy="0.0" ixz="0.0" iyy="6.47677333333e-07" iyz="0.0" izz="1.01666658333e-06" />
    </inertial>
  </link>
  <link name="link_1.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.054" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.027" />
    </collision>
    <inertial>
      <mass value="0.065" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="8.08728875979549e-05" ixy="1.48386162019941e-05" ixz="4.2343545689576e-06" iyy="2.85700490570738e-05" iyz="2.14347646011766e-05" izz="7.96647061621031e-05" />
    </inertial>
  </link>
  <link name="link_2.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0384" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.0192" />
    </collision>
    <inertial>
      <mass value="0.0355" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="2.7108908376807e-05" ixy="5.4115225794551e-06" ixz="2.85079817622615e-06" iyy="1.49716294427206e-05" iyz="7.93657186922407e-06" izz="2.66287347075153e-05" />
    </inertial>
  </link>
  <link name="link_3.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0267" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.01335" />
    </collision>
    <inertial>
      <mass value="0.0096" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.701248e-06" ixy="1.255968e-06" ixz="1.2936e-06" iyy="3.649312e-06" iyz="1.7622e-06" izz="4.701248e-06" />
    </inertial>
  </link>
  <link name="link_3.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <collision>
      <geometry>
        <sphere radius="0.012" />
      </geometry>
    </collision>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
  </link>
  <joint name="joint_0.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.47" upper="0.47" velocity="7" />
    <parent link="finger_base" />
    <child link="link_0.0" />
    <dynamics damping="3" friction="10" />
    <origin xyz="0 0 0" rpy="0 0 0" />
  </joint>
  <joint name="joint_1.0" type="revolute">
    <limit effort="15" lower="-0.196" upper="1.61" velocity="7" />
    <axis xyz="0 1 0" />
    <parent link="link_0.0" />
    <child link="link_1.0" />
    <origin xyz="0 0 0.0164" />
    <dynamics damping="3" friction="5" />
  </joint>
  <joint name="joint_2.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.174" upper="1.709" velocity="7" />
    <parent link="link_1.0" />
    <child link="link_2.0" />
    <origin xyz="0 0 0.054" />
    <dynamics damping="8" friction="10" />
  </joint>
  <joint name="joint_3.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.227" upper="1.618" velocity="7" />
    <parent link="link_2.0" />
    <child link="link_3.0" />
    <origin xyz="0 0 0.0384" />
    <dynamics damping="10" friction="12" />
  </joint>
  <joint name="joint_3.0_tip" type="fixed">
    <parent link="link_3.0" />
    <child link="link_3.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0267" />
  </joint>
</robot>
