<?xml version="1.0"?>
<robot name="allegro_thumb">
  <link name="thumb_base" />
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
    <collision>
      <geometry>
        <box size="0.0358 0.034 0.0455" />
      </geometry>
      <origin rpy="0 0 0" xyz="-0.0179 0.009 0.0145" />
    </collision>
    <inertial>
      <mass value="0.0176" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="1.96731938544998e-05" ixy="5.34714941558415e-06" ixz="3.28371818678657e-06" iyy="1.55885860593306e-05" iyz="5.0204641842028e-06" izz="1.97505895464656e-05" />
    </inertial>
  </link>
  <link name="link_13.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_13.0.STL" />
      </geometry>
      <material name="black">
        <color rgba=".2 .2 .2 1" />
      </material>
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0177" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.00885" />
    </collision>
    <inertial>
      <mass value="0.0119" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.3875110939419e-06" ixy="7.95929506936549e-07" ixz="1.35226331844583e-06" iyy="4.65422984297958e-06" iyz="1.18904291699917e-06" izz="4.34097290977866e-06" />
    </inertial>
  </link>
  <link name="link_14.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_14.0.STL" />
      </geometry>
      <material name="black">
                </material>
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0514" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.0257" />
    </collision>
    <inertial>
      <mass value="0.038" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="4.3811817294825e-05" ixy="8.18299639785789e-06" ixz="2.55404234759754e-06" iyy="1.66059448592103e-05" iyz="1.1844769255572e-05" izz="4.31323573125218e-05" />
    </inertial>
  </link>
  <link name="link_15.0">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0.STL" />
      </geometry>
      <material name="black">
                </material>
    </visual>
    <collision>
      <geometry>
        <box size="0.0196 0.0275 0.0423" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0.02115" />
    </collision>
    <inertial>
      <mass value="0.0388" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="3.29223173333e-05" ixy="8.042076e-06" ixz="5.2283e-06" iyy="1.47493026667e-5" iyz="1.1283525e-5" izz="3.29223173333e-05" />
    </inertial>
  </link>
  <link name="link_15.0_tip">
    <visual>
      <geometry>
        <mesh filename="package://example-robot-data/robots/allegro_hand_description/meshes/link_15.0_tip.STL" />
      </geometry>
      <material name="white">
        <color rgba=".9 .9 .9 1" />
      </material>
    </visual>
    <collision>
      <geometry>
        <sphere radius="0.012" />
      </geometry>
      <origin rpy="0 0 0" xyz="0 0 0" />
    </collision>
    <inertial>
      <mass value="0.0168" />
      <origin rpy="0 0 0" xyz="0 0 0" />
      <inertia ixx="9.68e-07" ixy="0" ixz="0" iyy="9.68e-07" iyz="0" izz="9.68e-07" />
    </inertial>
  </link>
  <joint name="joint_12.0" type="revolute">
    <axis xyz="-1 0 0" />
    <limit effort="15" lower="0.263" upper="1.396" velocity="7" />
    <parent link="thumb_base" />
    <child link="link_12.0" />
    <dynamics damping="3" friction="10" />
    <origin xyz="0 0 0" rpy="0 0 0" />
  </joint>
  <joint name="joint_13.0" type="revolute">
    <axis xyz="0 0 1" />
    <limit effort="15" lower="-0.105" upper="1.163" velocity="7" />
    <parent link="link_12.0" />
    <child link="link_13.0" />
    <origin xyz="-0.027 0.005 0.0399" />
    <dynamics damping="3" friction="5" />
  </joint>
  <joint name="joint_14.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.189" upper="1.644" velocity="7" />
    <parent link="link_13.0" />
    <child link="link_14.0" />
    <origin xyz="0 0 0.0177" />
    <dynamics damping="3" friction="10" />
  </joint>
  <joint name="joint_15.0" type="revolute">
    <axis xyz="0 1 0" />
    <limit effort="15" lower="-0.162" upper="1.719" velocity="7" />
    <parent link="link_14.0" />
    <child link="link_15.0" />
    <origin xyz="0 0 0.0514" />
    <dynamics damping="3" friction="12" />
  </joint>
  <joint name="joint_15.0_tip" type="fixed">
    <parent link="link_15.0" />
    <child link="link_15.0_tip" />
    <origin rpy="0 0 0" xyz="0 0 0.0423" />
  </joint>
</robot>
