<!--
  vla-steer embedded tabletop kitchen (LIBERO-style).
  Frame: x points away from the robot (toward the cabinet), y to the robot's left, z up; the table
  top is z = 0. The gripper is a parallel-jaw hand on three slide joints (x, y, z) driven by velocity
  actuators, with two finger slide joints (jaws close along x). It has no rotational joints, so the
  rotation dims of LIBERO's 7-D action are accepted and ignored.
  Collision groups: the drawer (contype 2) and the cabinet shell (contype 1, conaffinity 1) never
  touch each other; the gripper (3/3) touches both.
-->
<mujoco model="vla_steer_tabletop_kitchen">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <!-- Speed over looks: no shadows, no multisampling (anchors.md section 6). -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="2" numquads="1"/>
    <global offwidth="512" offheight="512"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>

  <default>
    <geom friction="1.0 0.01 0.001" solref="0.004 1"/>
    <joint armature="0.01"/>
    <default class="gripper">
      <geom contype="3" conaffinity="3" friction="1.5 0.02 0.002" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="drawer">
      <geom contype="2" conaffinity="2" rgba="0.62 0.45 0.30 1"/>
    </default>
    <default class="shell">
      <geom contype="1" conaffinity="1" rgba="0.55 0.40 0.27 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 1.5" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" rgba="0.35 0.37 0.40 1"/>
    <geom name="table" type="box" pos="0.05 0 -0.025" size="0.5 0.45 0.025" rgba="0.80 0.76 0.68 1"/>
    <geom name="back_wall" type="box" pos="0.7 0 0.3" size="0.02 1.2 0.6" rgba="0.72 0.78 0.82 1"
          contype="0" conaffinity="0"/>
    <geom name="robot_pedestal" type="box" pos="-0.55 0 -0.2" size="0.08 0.08 0.2" rgba="0.9 0.9 0.92 1"
          contype="0" conaffinity="0"/>

    <camera name="agentview" pos="-0.55 0 0.55" xyaxes="0 -1 0 0.610 0 0.793" fovy="50"/>

    <!-- Parallel-jaw gripper on x/y/z slides; grip_site is the point between the fingertips. -->
    <body name="gripper_base" pos="-0.15 0 0.25" gravcomp="1">
      <joint name="robot0_slide_x" type="slide" axis="1 0 0" range="-0.2 0.45" damping="0.5"/>
      <joint name="robot0_slide_y" type="slide" axis="0 1 0" range="-0.4 0.4" damping="0.5"/>
      <joint name="robot0_slide_z" type="slide" axis="0 0 1" range="-0.245 0.15" damping="0.5"/>
      <geom name="palm" class="gripper" type="box" size="0.015 0.03 0.012" mass="0.3"/>
      <geom name="wrist" class="gripper" type="cylinder" pos="0 0 0.06" size="0.012 0.05" mass="0.05"
            contype="0" conaffinity="0" rgba="0.85 0.85 0.88 1"/>
      <site name="grip_site" pos="0 0 -0.045" size="0.004" rgba="1 0 0 0"/>
      <camera name="robot0_eye_in_hand" pos="0 0 -0.014" xyaxes="0 -1 0 1 0 0" fovy="75"/>
      <body name="finger_left" pos="0.008 0 -0.045" gravcomp="1">
        <joint name="robot0_finger_joint1" type="slide" axis="1 0 0" range="0 0.04" damping="1"/>
        <geom name="finger_left_pad" class="gripper" type="box" size="0.006 0.012 0.03" mass="0.04"/>
      </body>
      <body name="finger_right" pos="-0.008 0 -0.045" gravcomp="1">
        <joint name="robot0_finger_joint2" type="slide" axis="1 0 0" range="-0.04 0" damping="1"/>
        <geom name="finger_right_pad" class="gripper" type="box" size="0.006 0.012 0.03" mass="0.04"/>
      </body>
    </body>

    <!-- Cabinet with a top drawer that opens toward the robot (slide qpos negative = open, as LIBERO). -->
    <body name="cabinet" pos="0.32 0.2 0">
      <geom name="cabinet_left" class="shell" type="box" pos="0 -0.105 0.15" size="0.1 0.005 0.15"/>
      <geom name="cabinet_right" class="shell" type="box" pos="0 0.105 0.15" size="0.1 0.005 0.15"/>
      <geom name="cabinet_back" class="shell" type="box" pos="0.095 0 0.15" size="0.005 0.1 0.15"/>
      <geom name="cabinet_top" class="shell" type="box" pos="0 0 0.295" size="0.1 0.11 0.005"/>
      <geom name="cabinet_lower_front" class="shell" type="box" pos="-0.095 0 0.082" size="0.005 0.1 0.082"
            rgba="0.60 0.44 0.30 1"/>
      <geom name="cabinet_divider" class="shell" type="box" pos="0 0 0.166" size="0.1 0.1 0.003"/>
      <body name="top_drawer" pos="0 0 0.22">
        <joint name="top_drawer_slide" type="slide" axis="1 0 0" range="-0.17 0" damping="8" frictionloss="0.3"/>
        <geom name="drawer_front" class="drawer" type="box" pos="-0.097 0 0" size="0.006 0.098 0.048" mass="0.2"/>
        <geom name="drawer_bottom" class="drawer" type="box" pos="0 0 -0.043" size="0.09 0.09 0.003" mass="0.1"/>
        <geom name="drawer_side_l" class="drawer" type="box" pos="0 -0.09 -0.015" size="0.09 0.003 0.03" mass="0.05"/>
        <geom name="drawer_side_r" class="drawer" type="box" pos="0 0.09 -0.015" size="0.09 0.003 0.03" mass="0.05"/>
        <geom name="drawer_back" class="drawer" type="box" pos="0.088 0 -0.015" size="0.003 0.09 0.03" mass="0.05"/>
        <geom name="handle_post_l" class="drawer" type="box" pos="-0.125 -0.04 0" size="0.024 0.005 0.005"
              mass="0.01" rgba="0.75 0.75 0.78 1"/>
        <geom name="handle_post_r" class="drawer" type="box" pos="-0.125 0.04 0" size="0.024 0.005 0.005"
              mass="0.01" rgba="0.75 0.75 0.78 1"/>
        <geom name="handle_bar" class="drawer" type="box" pos="-0.152 0 0" size="0.006 0.05 0.006"
              mass="0.02" rgba="0.80 0.80 0.84 1"/>
        <site name="handle_site" pos="-0.152 0 0" size="0.004" rgba="0 1 0 0"/>
      </body>
    </body>

    <!-- Stove with a lever knob on a vertical hinge; on at knob >= 0.5 rad (as LIBERO). -->
    <body name="stove" pos="0.13 -0.2 0">
      <geom name="stove_base" type="box" pos="0 0 0.01" size="0.08 0.08 0.01" rgba="0.18 0.18 0.20 1"/>
      <geom name="burner" type="cylinder" pos="0.01 0 0.0205" size="0.045 0.001" rgba="0.30 0.30 0.32 1"
            contype="0" conaffinity="0"/>
      <body name="knob" pos="-0.065 0 0.05">
        <joint name="stove_knob_hinge" type="hinge" axis="0 0 1" range="0 1.5" damping="0.02" frictionloss="0.01"/>
        <geom name="knob_cap" type="cylinder" size="0.012 0.008" rgba="0.85 0.85 0.85 1" mass="0.02"/>
        <geom name="knob_stem" type="cylinder" pos="0 0 -0.02" size="0.006 0.015" rgba="0.6 0.6 0.6 1"
              mass="0.01" contype="0" conaffinity="0"/>
        <geom name="knob_lever" type="box" pos="-0.03 0 0" size="0.03 0.005 0.007" rgba="0.85 0.15 0.12 1"
              mass="0.01"/>
      </body>
    </body>

    <body name="bowl" pos="-0.06 0.15 0.022">
      <freejoint name="bowl_joint"/>
      <geom name="bowl_body" type="cylinder" size="0.03 0.022" mass="0.08" rgba="0.95 0.95 0.97 1"
            friction="1.2 0.02 0.002"/>
      <geom name="bowl_inside" type="cylinder" pos="0 0 0.0215" size="0.024 0.001" rgba="0.30 0.55 0.80 1"
            contype="0" conaffinity="0" mass="0.001"/>
    </body>
    <body name="plate" pos="0 0 0.005">
      <freejoint name="plate_joint"/>
      <geom name="plate_body" type="cylinder" size="0.065 0.005" mass="0.2" rgba="0.90 0.85 0.55 1"/>
    </body>
    <body name="ketchup" pos="-0.16 -0.22 0.04">
      <freejoint name="ketchup_joint"/>
      <geom name="ketchup_body" type="box" size="0.018 0.018 0.04" mass="0.1" rgba="0.80 0.10 0.10 1"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="act_x" joint="robot0_slide_x" kv="60" forcerange="-40 40"/>
    <velocity name="act_y" joint="robot0_slide_y" kv="60" forcerange="-40 40"/>
    <velocity name="act_z" joint="robot0_slide_z" kv="60" forcerange="-40 40"/>
    <position name="act_finger1" joint="robot0_finger_joint1" kp="400" ctrlrange="0 0.04" forcerange="-15 15"/>
    <position name="act_finger2" joint="robot0_finger_joint2" kp="400" ctrlrange="-0.04 0" forcerange="-15 15"/>
  </actuator>
</mujoco>
