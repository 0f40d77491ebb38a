<?xml version="1.0"?>
<robot name="iiwa_allegro">
  <material name="Grey">
    <color rgba="0.2 0.2 0.2 1.0" />
  </material>
  <material name="Orange">
    <color rgba="1.0 0.423529411765 0.0392156862745 1.0" />
  </material>
  <material name="Blue">
    <color rgba="0.5 0.7 1.0 1.0" />
  </material>
  <link name="lbr_iiwa_link_0">
    <inertial>
      <origin rpy="0 0 0" xyz="-0.1 0 0.07" />
      <mass value="0.0" />
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_0.obj" />
      </geometry>
      <material name="Grey" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_0.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_1" type="revolute">
    <parent link="lbr_iiwa_link_0" />
    <child link="lbr_iiwa_link_1" />
    <origin rpy="0 0 0" xyz="0 0 0.1575" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.96705972839" upper="2.96705972839" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_1">
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.03 0.12" />
      <mass value="4" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.09" iyz="0" izz="0.02" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_1.obj" />
      </geometry>
      <material name="Blue" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_1.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_2" type="revolute">
    <parent link="lbr_iiwa_link_1" />
    <child link="lbr_iiwa_link_2" />
    <origin rpy="1.57079632679   0 3.14159265359" xyz="0 0 0.2025" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.09439510239" upper="2.09439510239" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_2">
    <inertial>
      <origin rpy="0 0 0" xyz="0.0003 0.059 0.042" />
      <mass value="4" />
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.044" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_2.obj" />
      </geometry>
      <material name="Blue" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_2.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_3" type="revolute">
    <parent link="lbr_iiwa_link_2" />
    <child link="lbr_iiwa_link_3" />
    <origin rpy="1.57079632679 0 3.14159265359" xyz="0 0.2045 0" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.96705972839" upper="2.96705972839" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_3">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.03 0.13" />
      <mass value="3" />
      <inertia ixx="0.08" ixy="0" ixz="0" iyy="0.075" iyz="0" izz="0.01" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_3.obj" />
      </geometry>
      <material name="Orange" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_3.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_4" type="revolute">
    <parent link="lbr_iiwa_link_3" />
    <child link="lbr_iiwa_link_4" />
    <origin rpy="1.57079632679 0 0" xyz="0 0 0.2155" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.09439510239" upper="2.09439510239" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_4">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.067 0.034" />
      <mass value="2.7" />
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.029" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_4.obj" />
      </geometry>
      <material name="Blue" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_4.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_5" type="revolute">
    <parent link="lbr_iiwa_link_4" />
    <child link="lbr_iiwa_link_5" />
    <origin rpy="-1.57079632679 3.14159265359 0" xyz="0 0.1845 0" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.96705972839" upper="2.96705972839" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_5">
    <inertial>
      <origin rpy="0 0 0" xyz="0.0001 0.021 0.076" />
      <mass value="1.7" />
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.005" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_5.obj" />
      </geometry>
      <material name="Blue" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_5.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_6" type="revolute">
    <parent link="lbr_iiwa_link_5" />
    <child link="lbr_iiwa_link_6" />
    <origin rpy="1.57079632679 0 0" xyz="0 0 0.2155" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-2.09439510239" upper="2.09439510239" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_6">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.0006 0.0004" />
      <mass value="1.8" />
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.0036" iyz="0" izz="0.0047" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_6.obj" />
      </geometry>
      <material name="Orange" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_6.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="lbr_iiwa_joint_7" type="revolute">
    <parent link="lbr_iiwa_link_6" />
    <child link="lbr_iiwa_link_7" />
    <origin rpy="-1.57079632679 3.14159265359 0" xyz="0 0.081 0" />
    <axis xyz="0 0 1" />
    <limit effort="300" lower="-3.05432619099" upper="3.05432619099" velocity="10" />
    <dynamics damping="0.5" />
  </joint>
  <link name="lbr_iiwa_link_7">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.02" />
      <mass value="0.3" />
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001" />
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_7.obj" />
      </geometry>
      <material name="Grey" />
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <geometry>
        <mesh filename="package://pybullet_data/kuka_iiwa/meshes/link_7.stl" />
      </geometry>
    </collision>
  </link>
  <joint name="allegro_mount" type="fixed">
    <parent link="lbr_iiwa_link_7" />
    <child link="palm_link" />
    <origin xyz="0 0 0.14" rpy="0 -0 0" />
  </joint>
  <link name="palm_link">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/base_link.STL" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0 " />
      <material name="black">
        <color rgba="0.2 0.2 0.2 1" />
      </material>
    </visual>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.0475" />
      <mass value="0.4154" />
      <inertia ixx="1e-4" ixy="0.0" ixz="0.0" iyy="1e-4" iyz="0.0" izz="1e-4" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/base_link.STL" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0 " />
    </collision>
  </link>
  <link name="link_0.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.01666658333e-06" ixy="0.0" ixz="0.0" iyy="6.47677333333e-07" iyz="0.0" izz="1.01666658333e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_0.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.47" upper="0.47" velocity="7" />
    <parent link="palm_link" />
    <child link="link_0.0" />
    <origin rpy="-0.08726646255 0 0" xyz="0 0.0435 -0.001542" />
    <dynamics damping="3" friction="10" />
  </joint>
  <link name="link_1.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.065" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="8.08728875979549e-05" ixy="1.48386162019941e-05" ixz="4.2343545689576e-06" iyy="2.85700490570738e-05" iyz="2.14347646011766e-05" izz="7.96647061621031e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_1.0" type="revolute">
    <limit effort="15" lower="-0.196" upper="1.61" velocity="7" />
    <axis xyz="0 1 0" />
    <parent link="link_0.0" />
    <child link="link_1.0" />
    <origin xyz="0 0 0.0164" />
    <dynamics damping="3" friction="5" />
  </joint>
  <link name="link_2.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0355" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="2.7108908376807e-05" ixy="5.4115225794551e-06" ixz="2.85079817622615e-06" iyy="1.49716294427206e-05" iyz="7.93657186922407e-06" izz="2.66287347075153e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_2.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.174" upper="1.709" velocity="7" />
    <parent link="link_1.0" />
    <child link="link_2.0" />
    <origin xyz="0 0 0.054" />
    <dynamics damping="8" friction="10" />
  </joint>
  <link name="link_3.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0096" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.701248e-06" ixy="1.255968e-06" ixz="1.2936e-06" iyy="3.649312e-06" iyz="1.7622e-06" izz="4.701248e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_3.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.227" upper="1.618" velocity="7" />
    <parent link="link_2.0" />
    <child link="link_3.0" />
    <origin xyz="0 0 0.0384" />
    <dynamics damping="10" friction="12" />
  </joint>
  <link name="link_3.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_3.0_tip" type="fixed">
    <parent link="link_3.0" />
    <child link="link_3.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0267" />
  </joint>
  <link name="link_4.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.01666658333e-06" ixy="0.0" ixz="0.0" iyy="6.47677333333e-07" iyz="0.0" izz="1.01666658333e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_4.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.47" upper="0.47" velocity="7" />
    <parent link="palm_link" />
    <child link="link_4.0" />
    <origin rpy="0.0 0 0" xyz="0 0 0.0007" />
    <dynamics damping="3" friction="10" />
  </joint>
  <link name="link_5.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.065" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="8.08728875979549e-05" ixy="1.48386162019941e-05" ixz="4.2343545689576e-06" iyy="2.85700490570738e-05" iyz="2.14347646011766e-05" izz="7.96647061621031e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_5.0" type="revolute">
    <limit effort="15" lower="-0.196" upper="1.61" velocity="7" />
    <axis xyz="0 1 0" />
    <parent link="link_4.0" />
    <child link="link_5.0" />
    <origin xyz="0 0 0.0164" />
    <dynamics damping="3" friction="5" />
  </joint>
  <link name="link_6.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0355" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="2.7108908376807e-05" ixy="5.4115225794551e-06" ixz="2.85079817622615e-06" iyy="1.49716294427206e-05" iyz="7.93657186922407e-06" izz="2.66287347075153e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_6.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.174" upper="1.709" velocity="7" />
    <parent link="link_5.0" />
    <child link="link_6.0" />
    <origin xyz="0 0 0.054" />
    <dynamics damping="8" friction="10" />
  </joint>
  <link name="link_7.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0096" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.701248e-06" ixy="1.255968e-06" ixz="1.2936e-06" iyy="3.649312e-06" iyz="1.7622e-06" izz="4.701248e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_7.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.227" upper="1.618" velocity="7" />
    <parent link="link_6.0" />
    <child link="link_7.0" />
    <origin xyz="0 0 0.0384" />
    <dynamics damping="10" friction="12" />
  </joint>
  <link name="link_7.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_7.0_tip" type="fixed">
    <parent link="link_7.0" />
    <child link="link_7.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0267" />
  </joint>
  <link name="link_8.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.01666658333e-06" ixy="0.0" ixz="0.0" iyy="6.47677333333e-07" iyz="0.0" izz="1.01666658333e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_0.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_8.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.47" upper="0.47" velocity="7" />
    <parent link="palm_link" />
    <child link="link_8.0" />
    <origin rpy="0.08726646255 0 0" xyz="0 -0.0435 -0.001542" />
    <dynamics damping="3" friction="10" />
  </joint>
  <link name="link_9.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.065" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="8.08728875979549e-05" ixy="1.48386162019941e-05" ixz="4.2343545689576e-06" iyy="2.85700490570738e-05" iyz="2.14347646011766e-05" izz="7.96647061621031e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_1.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_9.0" type="revolute">
    <limit effort="15" lower="-0.196" upper="1.61" velocity="7" />
    <axis xyz="0 1 0" />
    <parent link="link_8.0" />
    <child link="link_9.0" />
    <origin xyz="0 0 0.0164" />
    <dynamics damping="3" friction="5" />
  </joint>
  <link name="link_10.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0355" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="2.7108908376807e-05" ixy="5.4115225794551e-06" ixz="2.85079817622615e-06" iyy="1.49716294427206e-05" iyz="7.93657186922407e-06" izz="2.66287347075153e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_2.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_10.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.174" upper="1.709" velocity="7" />
    <parent link="link_9.0" />
    <child link="link_10.0" />
    <origin xyz="0 0 0.054" />
    <dynamics damping="8" friction="10" />
  </joint>
  <link name="link_11.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
      <material name="black" />
    </visual>
    <inertial>
      <mass value="0.0096" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.701248e-06" ixy="1.255968e-06" ixz="1.2936e-06" iyy="3.649312e-06" iyz="1.7622e-06" izz="4.701248e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_11.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.227" upper="1.618" velocity="7" />
    <parent link="link_10.0" />
    <child link="link_11.0" />
    <origin xyz="0 0 0.0384" />
    <dynamics damping="10" friction="12" />
  </joint>
  <link name="link_11.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_3.0_tip.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_11.0_tip" type="fixed">
    <parent link="link_11.0" />
    <child link="link_11.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0267" />
  </joint>
  <link name="link_12.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_12.0_right.STL" />
      </geometry>
      <material name="black">
        <color rgba=".2 .2 .2 1" />
      </material>
      <origin rpy="0 0 0" xyz="0 0 0" />
    </visual>
    <inertial>
      <mass value="0.0176" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.96731938544998e-05" ixy="5.34714941558415e-06" ixz="3.28371818678657e-06" iyy="1.55885860593306e-05" iyz="5.0204641842028e-06" izz="1.97505895464656e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_12.0_right.STL" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0" />
    </collision>
  </link>
  <joint name="joint_12.0" type="revolute">
    <axis xyz="-1 0 0" />
    <limit effort="15" lower="0.263" upper="1.396" velocity="7" />
    <parent link="palm_link" />
    <child link="link_12.0" />
    <origin rpy="0 -1.65806278845 -1.5707963259" xyz="-0.0182 0.019333 -0.045987" />
    <dynamics damping="3" friction="10" />
  </joint>
  <link name="link_13.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_13.0.STL" />
      </geometry>
      <material name="black">
        <color rgba=".2 .2 .2 1" />
      </material>
    </visual>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.3875110939419e-06" ixy="7.95929506936549e-07" ixz="1.35226331844583e-06" iyy="4.65422984297958e-06" iyz="1.18904291699917e-06" izz="4.34097290977866e-06" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_13.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_13.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.105" upper="1.163" velocity="7" />
    <parent link="link_12.0" />
    <child link="link_13.0" />
    <origin xyz="-0.027 0.005 0.0399" />
    <dynamics damping="3" friction="5" />
  </joint>
  <link name="link_14.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_14.0.STL" />
      </geometry>
      <material name="black">
                </material>
    </visual>
    <inertial>
      <mass value="0.038" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.3811817294825e-05" ixy="8.18299639785789e-06" ixz="2.55404234759754e-06" iyy="1.66059448592103e-05" iyz="1.1844769255572e-05" izz="4.31323573125218e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_14.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_14.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.189" upper="1.644" velocity="7" />
    <parent link="link_13.0" />
    <child link="link_14.0" />
    <origin xyz="0 0 0.0177" />
    <dynamics damping="3" friction="10" />
  </joint>
  <link name="link_15.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0.STL" />
      </geometry>
      <material name="black">
                </material>
    </visual>
    <inertial>
      <mass value="0.0388" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="3.29223173333e-05" ixy="8.042076e-06" ixz="5.2283e-06" iyy="1.47493026667e-5" iyz="1.1283525e-5" izz="3.29223173333e-05" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_15.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.162" upper="1.719" velocity="7" />
    <parent link="link_14.0" />
    <child link="link_15.0" />
    <origin xyz="0 0 0.0514" />
    <dynamics damping="3" friction="12" />
  </joint>
  <link name="link_15.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0_tip.STL" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_15.0_tip" type="fixed">
    <parent link="link_15.0" />
    <child link="link_15.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0423" />
  </joint>
</robot>
