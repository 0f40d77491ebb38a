<?xml version="1.0"?>
<robot name="allegro_palm">
  <link name="palm_base" />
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
    <collision>
      <origin rpy="0 0 0" xyz="-0.009300 0 -0.0475" />
      <geometry>
        <box size="0.0408 0.1130 0.095" />
      </geometry>
    </collision>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.0475" />
      <mass value="0.4154" />
      <inertia ixx="1e-4" ixy="0.0" ixz="0.0" iyy="1e-4" iyz="0.0" izz="1e-4" />
    </inertial>
  </link>
  <joint name="palm_base_to_palm_link" type="fixed">
    <parent link="palm_base" />
    <child link="palm_link" />
    <origin xyz="0 0 0" rpy="0 0 0" />
  </joint>
</robot>
