<?xml version="1.0"?>
<!--
  AMBER 3, the planar 7-link biped of Chao, Powell, Ames and Hur (ACC 2016).
  Parameters: the first author's public model, repository KennethChao/Amber3_FlatFeet,
  dynamics_embedding/body_struct.yaml and basic_Amber_3.0_v02.nb:
    torso  10.41876 kg, COM 0.2511 m above the hip, I = 0.147542602 kg m^2
    thigh   3.86506 kg, length 0.4064 m, COM 0.18672 m from the hip, I = 0.028425222845823703
    shank   3.86506 kg, length 0.4064 m, COM 0.18672 m from the knee, I = 0.028425222845823703
    foot    1.151 kg, ankle 0.0508 m above the sole, toe 0.1524 m ahead of and heel 0.0508 m behind
            the ankle; COM 0.00687 m above the sole and 0.11451 m behind the toe (= 0.03789 m ahead
            of the ankle, body_struct.yaml stance-foot entry), I = 0.008982671224802546
    reflected motor inertia ("largeMotors" in body_struct.yaml) 0.4195543 kg m^2 on each of the six
    joints, modelled as armature (set by the loader: URDF has no armature tag).
  Total mass 28.181 kg. Only Iyy matters in the sagittal plane; Ixx and Izz are set equal to it so
  the inertia is physically valid.
  Frames: x forward, z up, pitch about +y (positive pitch leans the torso forward; positive hip
  swings the thigh backwards; positive knee folds the shank backwards, as a human knee).
  Planar base: three separate joints PX -> PZ -> RY (a composite joint gives a wrong
  getFrameJacobianTimeVariation in Pinocchio 4.1, docs/design.md §2).
  Joint limits are not here: they are the robot file's [limits] (amber3.toml). The <limit> tags of the
  six joints are placeholders the URDF format requires of a revolute joint (+-pi, no effort, no speed);
  the loader replaces them in the model. The sole geometry IS here (the *_sole, *_toe, *_heel frames)
  and nowhere else.
  Visual geometry (drawing only; MuJoCo's URDF import discards <visual>, Pinocchio's model ignores it):
    thigh and shank cylinders 0.4064 m long (radius 0.025 m) from joint to joint; the foot a box from
    the heel 0.0508 m behind to the toe 0.1524 m ahead of the ankle and from the sole up to the ankle
    axis 0.0508 m above it (the dimensions above); the torso a box from the hip axis up to twice its
    COM height (2 x 0.2511 m), which the model files do not give: a drawing choice. The robot is
    planar, so the legs' visuals are drawn 0.09 m to the left (+y) and right (-y) of the sagittal
    plane to be told apart in 3-D; no joint or inertial element depends on that offset.
-->
<robot name="amber3">
  <material name="torso_grey"><color rgba="0.45 0.45 0.48 1"/></material>
  <material name="left_blue"><color rgba="0.16 0.43 0.86 1"/></material>
  <material name="right_orange"><color rgba="0.92 0.51 0.12 1"/></material>
  <link name="world"/>
  <link name="base_x_link"/>
  <link name="base_z_link"/>
  <joint name="base_x" type="prismatic">
    <parent link="world"/><child link="base_x_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1000" upper="1000" effort="0" velocity="100"/>
  </joint>
  <joint name="base_z" type="prismatic">
    <parent link="base_x_link"/><child link="base_z_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-10" upper="10" effort="0" velocity="100"/>
  </joint>
  <joint name="base_pitch" type="revolute">
    <parent link="base_z_link"/><child link="torso"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="100"/>
  </joint>
  <!-- torso frame origin is at the hip axis -->
  <link name="torso">
    <inertial>
      <origin xyz="0 0 0.2511" rpy="0 0 0"/>
      <mass value="10.41876"/>
      <inertia ixx="0.1475426" ixy="0" ixz="0" iyy="0.1475426" iyz="0" izz="0.1475426"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.2511" rpy="0 0 0"/>
      <geometry><box size="0.12 0.26 0.5022"/></geometry>
      <material name="torso_grey"/>
    </visual>
  </link>
  <link name="torso_imu"/>
  <joint name="torso_imu_mount" type="fixed">
    <parent link="torso"/><child link="torso_imu"/>
    <origin xyz="0 0 0.2511" rpy="0 0 0"/>
  </joint>
  <link name="left_thigh">
    <inertial>
      <origin xyz="0 0 -0.18672" rpy="0 0 0"/>
      <mass value="3.86506"/>
      <inertia ixx="0.0284252" ixy="0" ixz="0" iyy="0.0284252" iyz="0" izz="0.0284252"/>
    </inertial>
    <visual>
      <origin xyz="0 0.09 -0.2032" rpy="0 0 0"/>
      <geometry><cylinder radius="0.025" length="0.4064"/></geometry>
      <material name="left_blue"/>
    </visual>
  </link>
  <link name="left_shank">
    <inertial>
      <origin xyz="0 0 -0.18672" rpy="0 0 0"/>
      <mass value="3.86506"/>
      <inertia ixx="0.0284252" ixy="0" ixz="0" iyy="0.0284252" iyz="0" izz="0.0284252"/>
    </inertial>
    <visual>
      <origin xyz="0 0.09 -0.2032" rpy="0 0 0"/>
      <geometry><cylinder radius="0.025" length="0.4064"/></geometry>
      <material name="left_blue"/>
    </visual>
  </link>
  <link name="left_foot">
    <inertial>
      <origin xyz="0.03789 0 -0.04393" rpy="0 0 0"/>
      <mass value="1.151"/>
      <inertia ixx="0.0089827" ixy="0" ixz="0" iyy="0.0089827" iyz="0" izz="0.0089827"/>
    </inertial>
    <visual>
      <origin xyz="0.0508 0.09 -0.0254" rpy="0 0 0"/>
      <geometry><box size="0.2032 0.07 0.0508"/></geometry>
      <material name="left_blue"/>
    </visual>
  </link>
  <joint name="left_hip" type="revolute">
    <parent link="torso"/><child link="left_thigh"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <joint name="left_knee" type="revolute">
    <parent link="left_thigh"/><child link="left_shank"/>
    <origin xyz="0 0 -0.4064" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <joint name="left_ankle" type="revolute">
    <parent link="left_shank"/><child link="left_foot"/>
    <origin xyz="0 0 -0.4064" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <!-- sole frames: the sole point under the ankle (contact frame), toe and heel edges -->
  <link name="left_sole"/>
  <joint name="left_sole_mount" type="fixed">
    <parent link="left_foot"/><child link="left_sole"/>
    <origin xyz="0 0 -0.0508" rpy="0 0 0"/>
  </joint>
  <link name="left_toe"/>
  <joint name="left_toe_mount" type="fixed">
    <parent link="left_foot"/><child link="left_toe"/>
    <origin xyz="0.1524 0 -0.0508" rpy="0 0 0"/>
  </joint>
  <link name="left_heel"/>
  <joint name="left_heel_mount" type="fixed">
    <parent link="left_foot"/><child link="left_heel"/>
    <origin xyz="-0.0508 0 -0.0508" rpy="0 0 0"/>
  </joint>
  <link name="right_thigh">
    <inertial>
      <origin xyz="0 0 -0.18672" rpy="0 0 0"/>
      <mass value="3.86506"/>
      <inertia ixx="0.0284252" ixy="0" ixz="0" iyy="0.0284252" iyz="0" izz="0.0284252"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.09 -0.2032" rpy="0 0 0"/>
      <geometry><cylinder radius="0.025" length="0.4064"/></geometry>
      <material name="right_orange"/>
    </visual>
  </link>
  <link name="right_shank">
    <inertial>
      <origin xyz="0 0 -0.18672" rpy="0 0 0"/>
      <mass value="3.86506"/>
      <inertia ixx="0.0284252" ixy="0" ixz="0" iyy="0.0284252" iyz="0" izz="0.0284252"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.09 -0.2032" rpy="0 0 0"/>
      <geometry><cylinder radius="0.025" length="0.4064"/></geometry>
      <material name="right_orange"/>
    </visual>
  </link>
  <link name="right_foot">
    <inertial>
      <origin xyz="0.03789 0 -0.04393" rpy="0 0 0"/>
      <mass value="1.151"/>
      <inertia ixx="0.0089827" ixy="0" ixz="0" iyy="0.0089827" iyz="0" izz="0.0089827"/>
    </inertial>
    <visual>
      <origin xyz="0.0508 -0.09 -0.0254" rpy="0 0 0"/>
      <geometry><box size="0.2032 0.07 0.0508"/></geometry>
      <material name="right_orange"/>
    </visual>
  </link>
  <joint name="right_hip" type="revolute">
    <parent link="torso"/><child link="right_thigh"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <joint name="right_knee" type="revolute">
    <parent link="right_thigh"/><child link="right_shank"/>
    <origin xyz="0 0 -0.4064" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <joint name="right_ankle" type="revolute">
    <parent link="right_shank"/><child link="right_foot"/>
    <origin xyz="0 0 -0.4064" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="0" velocity="0"/>
  </joint>
  <!-- sole frames: the sole point under the ankle (contact frame), toe and heel edges -->
  <link name="right_sole"/>
  <joint name="right_sole_mount" type="fixed">
    <parent link="right_foot"/><child link="right_sole"/>
    <origin xyz="0 0 -0.0508" rpy="0 0 0"/>
  </joint>
  <link name="right_toe"/>
  <joint name="right_toe_mount" type="fixed">
    <parent link="right_foot"/><child link="right_toe"/>
    <origin xyz="0.1524 0 -0.0508" rpy="0 0 0"/>
  </joint>
  <link name="right_heel"/>
  <joint name="right_heel_mount" type="fixed">
    <parent link="right_foot"/><child link="right_heel"/>
    <origin xyz="-0.0508 0 -0.0508" rpy="0 0 0"/>
  </joint>
</robot>
