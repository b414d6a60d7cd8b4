<!--
  The Mimir rig, described once: a ROBOTIS OpenManipulator-X on its platform, the floor,
  the lever with its ArUco markers, and three cameras. Read by MuJoCo (sim/) and by Drake (safety/).

  World frame = the arm's base frame (ROBOTIS): joint 1's axis at x = 0.012, z = 0.017; X toward
  the lever, Z up. Joint origins, ranges, masses and the servo fit: shared/FACTS.md §1.
  Collision geometry is primitives that wrap the real parts; names say what each part is, and
  models/scene.py maps them to what a contact touches (floor, platform, lever housing, ...).
  The lever base x is a parameter: sim/ moves body "lever_base" along X within [0.23, 0.28] m.
-->
<mujoco model="mimir_rig">
  <compiler angle="radian" autolimits="true" texturedir="assets"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <geom contype="1" conaffinity="1" friction="1 0.005 0.0001" solref="0.004 1"/>
    <default class="arm_joint">
      <!-- ROBOTIS's MuJoCo fit of the XM430-W350 position servo -->
      <joint armature="0.1" frictionloss="0.1" damping="0"/>
      <position kp="50" dampratio="1" forcerange="-4.1 4.1"/>
    </default>
    <default class="finger">
      <joint type="slide" range="-0.010 0.019" armature="0.1" frictionloss="0.01"/>
      <geom type="box" size="0.024 0.004 0.010" rgba="0.25 0.25 0.28 1" friction="1.5 0.01 0.001"
            condim="6"/>
    </default>
    <default class="marker">
      <geom type="box" size="0.0003 0.01225 0.01225" contype="0" conaffinity="0" group="1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.62 0.52 0.38" rgb2="0.58 0.48 0.35"/>
    <material name="wood" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="servo" rgba="0.12 0.12 0.13 1"/>
    <material name="bracket" rgba="0.85 0.85 0.87 1"/>
    <material name="lever" rgba="0.95 0.95 0.95 1"/>
    <!-- one cube texture per marker: the marker on the face toward the arm (-X), white elsewhere;
         the PNGs are made by models/markers.py from OpenCV's DICT_6X6_250 -->
    <texture name="aruco_0" type="cube" file="aruco_0.png" gridsize="3 4" gridlayout=".U..LFRB.D.."/>
    <texture name="aruco_1" type="cube" file="aruco_1.png" gridsize="3 4" gridlayout=".U..LFRB.D.."/>
    <texture name="aruco_3" type="cube" file="aruco_3.png" gridsize="3 4" gridlayout=".U..LFRB.D.."/>
    <material name="aruco_0" texture="aruco_0"/>
    <material name="aruco_1" texture="aruco_1"/>
    <material name="aruco_3" texture="aruco_3"/>
    <texture name="aruco_5" type="cube" file="aruco_5.png" gridsize="3 4" gridlayout=".U..LFRB.D.."/>
    <material name="aruco_5" texture="aruco_5"/>
    <texture name="aruco_6" type="cube" file="aruco_6.png" gridsize="3 4" gridlayout=".U..LFRB.D.."/>
    <material name="aruco_6" texture="aruco_6"/>
  </asset>

  <worldbody>
    <light name="top" pos="0.2 0 1.2" dir="0 0 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light name="side" pos="-0.4 -0.6 0.8" dir="0.4 0.6 -0.8" diffuse="0.35 0.35 0.35" castshadow="false"/>

    <!-- a thin box, not a plane: Drake has no box/half-space distance -->
    <geom name="floor" type="box" pos="0.15 0 -0.03" size="0.6 0.6 0.01" material="wood"/>
    <geom name="platform" type="box" pos="0.005 0 -0.01" size="0.07 0.07 0.01" material="bracket"/>

    <camera name="operator" pos="0.2 -0.75 0.45" xyaxes="1 0 0 0 0.5 0.866" fovy="42"/>

    <!-- The lever camera (eye-to-hand): a RealSense D435 (90 x 25 x 25 mm) on a post beside the lever,
         on the housing's side (-Y), its lens at the hinge's height 0.43 m from marker 5 (the dial on
         the hinge axle's far end, below), looking along the hinge axis, so the marker turns in the
         image plane with the handle. From -Y the dial is nearer the camera than any part of the arm
         can come: on +Y the palm (84 mm wide) and on -Y the end-effector camera hid it from some
         poses. 0.54 m from the lever: out of the arm's reach (0.39 m). Visual only (contype 0). -->
    <camera name="lever_camera" pos="0.255 -0.5378 0.04" xyaxes="1 0 0 0 0 1" fovy="42"/>
    <geom name="lever_camera_body" type="box" pos="0.255 -0.5503 0.04" size="0.045 0.0125 0.0125" material="servo"
          contype="0" conaffinity="0"/>
    <geom name="lever_camera_post" type="cylinder" fromto="0.255 -0.5503 -0.02 0.255 -0.5503 0.0275" size="0.006"
          material="bracket" contype="0" conaffinity="0"/>

    <body name="link1">
      <inertial pos="0.003 0 0.0085" mass="0.0791" diaginertia="3e-5 4e-5 6e-5"/>
      <geom name="link1_base" type="box" pos="0.005 0 0.0085" size="0.035 0.03 0.0085" material="bracket"/>

      <body name="link2" pos="0.012 0 0.017">
        <joint name="joint1" class="arm_joint" type="hinge" axis="0 0 1" range="-2.82743 2.82743"/>
        <inertial pos="0 0 0.03" mass="0.0984" diaginertia="4.8e-5 4.0e-5 2.9e-5"/>
        <geom name="link2_servo" type="box" pos="0 0 0.035" size="0.018 0.024 0.035" material="servo"/>

        <body name="link3" pos="0 0 0.0595">
          <joint name="joint2" class="arm_joint" type="hinge" axis="0 1 0" range="-1.79071 1.5708"/>
          <inertial pos="0.0103 0.0004 0.1017" mass="0.1385" diaginertia="2.8e-4 2.7e-4 2.9e-5"/>
          <geom name="link3_upper_arm" type="capsule" fromto="0.005 0 0.01 0.022 0 0.12" size="0.017"
                material="bracket"/>

          <body name="link4" pos="0.024 0 0.128">
            <joint name="joint3" class="arm_joint" type="hinge" axis="0 1 0" range="-0.942478 1.3823"/>
            <inertial pos="0.09 0.0004 0" mass="0.1327" diaginertia="2.8e-5 2.0e-4 2.0e-4"/>
            <geom name="link4_forearm" type="capsule" fromto="0.01 0 0 0.11 0 0" size="0.016" material="bracket"/>

            <body name="link5" pos="0.124 0 0">
              <joint name="joint4" class="arm_joint" type="hinge" axis="0 1 0" range="-1.79071 2.04204"/>
              <inertial pos="0.045 0 0.005" mass="0.1433" diaginertia="5e-5 1e-4 1e-4"/>
              <geom name="link5_wrist" type="capsule" fromto="0.005 0 0 0.05 0 0" size="0.017" material="servo"/>
              <geom name="link5_palm" type="box" pos="0.068 0 0" size="0.014 0.042 0.015" material="bracket"/>
              <!-- RealSense D435 on the gripper; pose from thesis eq. 3.7 (camera -> end effector).
                   MuJoCo cameras look along -Z with Y up: OpenCV's frame turned half a turn about X. -->
              <camera name="ee_camera" pos="0.059 -0.076 0.0325" xyaxes="0 0 -1 0 -1 0" fovy="42"/>
              <geom name="ee_camera_body" type="box" pos="0.0715 -0.076 0.0325" size="0.0125 0.0125 0.045"
                    material="servo"/>
              <site name="tool" pos="0.126 0 0" size="0.004" rgba="1 0.2 0.2 1" group="2"/>

              <body name="finger_left" pos="0.0817 0.021 0">
                <joint name="gripper_left" class="finger" axis="0 1 0"/>
                <inertial pos="0.024 0.003 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
                <geom name="finger_left" class="finger" pos="0.024 0.003 0"/>
              </body>
              <body name="finger_right" pos="0.0817 -0.021 0">
                <joint name="gripper_right" class="finger" axis="0 -1 0"/>
                <inertial pos="0.024 -0.003 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
                <geom name="finger_right" class="finger" pos="0.024 -0.003 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The lever: a housing beside the handle (the potentiometer sits in it) and a handle on a
         hinge about -Y, so a positive angle tips the handle toward the arm. The hinge's friction is
         hard (solref/solimp) so the handle holds its angle under gravity instead of creeping. -->
    <body name="lever_base" pos="0.245 0 0.04">
      <geom name="lever_housing" type="box" pos="0 -0.055 -0.0225" size="0.035 0.025 0.0375" material="servo"/>
      <!-- the hinge axle, through the housing and 25 mm beyond its -Y face, where the dial (marker 5) sits -->
      <geom name="lever_axle" type="cylinder" fromto="0 -0.1048 0 0 -0.017 0" size="0.004" material="bracket"
            contype="0" conaffinity="0"/>
      <site name="lever_hinge" size="0.003" rgba="0.2 0.2 1 1" group="2"/>
      <!-- marker 6 for locating the lever camera: 60 mm on a white 68 mm plate on a bracket of the lever
           base, facing the camera 133 mm nearer it than marker 5 and beside the dial's sweep (70 mm to
           +X, its centre 24 mm below the hinge), so the camera's pose rests on corners at two depths.
           A calibration fixture: fitted while the camera is located and taken off after, so visual
           only (not an obstacle here nor in the safety model) -->
      <geom name="calibration_marker_plate" type="box" pos="0.07 -0.2378 -0.024" size="0.034 0.0001 0.034"
            material="lever" contype="0" conaffinity="0" group="1"/>
      <geom name="aruco_6" class="marker" pos="0.07 -0.2381 -0.024" xyaxes="0 1 0 -1 0 0" size="0.0003 0.030 0.030"
            material="aruco_6"/>
      <body name="lever_handle">
        <joint name="lever" type="hinge" axis="0 -1 0" range="-1.57 1.57" frictionloss="0.05" damping="0.01"
               armature="0.005" solreffriction="0.002 1" solimpfriction="0.99 0.999 0.001"/>
        <inertial pos="0 0 0.045" mass="0.03" diaginertia="2.3e-5 2.1e-5 3.6e-6"/>
        <geom name="lever_handle" type="box" pos="0 0 0.045" size="0.006 0.017 0.045" material="lever"
              friction="1.5 0.01 0.001" condim="6"/>
        <site name="lever_tip" pos="0 0 0.09" size="0.003" rgba="0.2 0.2 1 1" group="2"/>
        <!-- the marker (object) frame of thesis eq. 3.10: origin at the lower corner of marker 3 on the
             +Y side, X out of the face toward the arm, Z along the handle -->
        <site name="marker_frame" pos="-0.0066 0.01225 0.0103" xyaxes="-1 0 0 0 -1 0"
              size="0.002" group="2"/>
        <geom name="aruco_3" class="marker" pos="-0.0063 0 0.02255" material="aruco_3"/>
        <geom name="aruco_1" class="marker" pos="-0.0063 0 0.04855" material="aruco_1"/>
        <geom name="aruco_0" class="marker" pos="-0.0063 0 0.07455" material="aruco_0"/>
        <!-- marker 5 for the lever camera: 40 mm, on a white 52 mm plate, the dial: on the hinge axle 25 mm
             beyond the housing's -Y face, centred on the axis, turning with the handle, facing -Y; the
             geom's -X face is the marker. The dial is an obstacle (the arm must keep clear of it) -->
        <geom name="hinge_marker_plate" type="box" pos="0 -0.1049 0" size="0.026 0.0001 0.026" material="lever"/>
        <geom name="aruco_5" class="marker" pos="0 -0.1051 0" xyaxes="0 1 0 -1 0 0" size="0.0003 0.020 0.020"
              material="aruco_5"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- link1 is welded to the world, so MuJoCo's parent/child filter does not cover this pair -->
    <exclude body1="link1" body2="link2"/>
  </contact>

  <equality>
    <!-- the two fingers are mirrored, driven by one servo -->
    <joint name="fingers_mirrored" joint1="gripper_right" joint2="gripper_left" polycoef="0 1 0 0 0"/>
  </equality>

  <actuator>
    <position name="joint1" class="arm_joint" joint="joint1" ctrlrange="-2.82743 2.82743"/>
    <position name="joint2" class="arm_joint" joint="joint2" ctrlrange="-1.79071 1.5708"/>
    <position name="joint3" class="arm_joint" joint="joint3" ctrlrange="-0.942478 1.3823"/>
    <position name="joint4" class="arm_joint" joint="joint4" ctrlrange="-1.79071 2.04204"/>
    <position name="gripper" joint="gripper_left" kp="200" dampratio="1" forcerange="-5 5"
              ctrlrange="-0.010 0.019"/>
  </actuator>
</mujoco>
