<!--
  PSM-like instrument arm with an EndoWrist large-needle-driver-like tool.
  Frame: the model root sits at the remote centre of motion (RCM, the port). Its +z axis is the
  nominal shaft direction pointing into the patient; insertion moves the tool tip along it.
  Chain: outer_yaw (about y) -> outer_pitch (about x) -> insertion (slide along z) -> roll (about z)
         -> wrist_pitch (about x, at the shaft tip) -> wrist_yaw (about y, 9.1 mm further)
         -> jaw_1 / jaw_2 (about y, on the yaw axis; gripper angle = jaw_1 - jaw_2).
  The control point ("tooltip" site) lies 10.2 mm past the yaw axis, between the jaw tips.
  Dimensions and limits follow the da Vinci 8 mm large needle driver (see README.md).
-->
<mujoco model="psm">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="psm">
      <joint damping="0.02" armature="0.0005" frictionloss="0"/>
      <geom contype="0" conaffinity="0" group="2" material="psm_metal"/>
      <position kp="60" dampratio="1" forcerange="-50 50"/>
      <site group="4" size="0.001"/>
      <default class="psm_slide">
        <joint type="slide" damping="2" armature="0.05"/>
        <position kp="4000" dampratio="1" forcerange="-200 200"/>
      </default>
      <default class="psm_wrist">
        <joint damping="0.0005" armature="0.00002"/>
        <position kp="1.5" dampratio="1" forcerange="-5 5"/>
      </default>
      <default class="psm_jaw">
        <joint damping="0.0002" armature="0.00001"/>
        <position kp="0.5" dampratio="1" forcerange="-2 2"/>
      </default>
      <default class="psm_shaft_geom">
        <geom type="cylinder" material="psm_shaft"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="psm_shaft" rgba="0.06 0.06 0.07 1" specular="0.6" shininess="0.6"/>
    <material name="psm_metal" rgba="0.62 0.63 0.66 1" specular="0.9" shininess="0.8" reflectance="0.1"/>
    <material name="psm_jaw" rgba="0.75 0.75 0.78 1" specular="1" shininess="0.9"/>
  </asset>

  <worldbody>
    <body name="yaw_link" childclass="psm" gravcomp="1">
      <joint name="outer_yaw" type="hinge" axis="0 1 0" range="-1.5994 1.5994"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
      <body name="pitch_link" gravcomp="1">
        <joint name="outer_pitch" type="hinge" axis="1 0 0" range="-0.9425 0.9425"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="shaft" gravcomp="1">
          <!-- body origin = shaft tip (wrist pitch axis); insertion = its distance from the RCM -->
          <joint name="insertion" class="psm_slide" axis="0 0 1" range="0 0.24"/>
          <inertial pos="0 0 -0.2" mass="0.08" diaginertia="1e-3 1e-3 1e-6"/>
          <body name="roll_link" gravcomp="1">
            <joint name="roll" type="hinge" axis="0 0 1" range="-3.0543 3.0543"/>
            <inertial pos="0 0 -0.2" mass="0.02" diaginertia="1e-4 1e-4 1e-6"/>
            <geom name="shaft" class="psm_shaft_geom" size="0.004 0.225" pos="0 0 -0.2285"/>
            <geom name="shaft_collar" type="cylinder" size="0.0042 0.0015" pos="0 0 -0.0015"/>
            <body name="wrist_pitch_link" gravcomp="1">
              <joint name="wrist_pitch" class="psm_wrist" axis="1 0 0" range="-1.3963 1.3963"/>
              <inertial pos="0 0 0.0045" mass="0.002" diaginertia="2e-8 2e-8 1e-8"/>
              <geom name="clevis" type="capsule" size="0.0033" fromto="0 0 0.0012 0 0 0.0079"/>
              <body name="wrist_yaw_link" pos="0 0 0.0091" gravcomp="1">
                <joint name="wrist_yaw" class="psm_wrist" axis="0 1 0" range="-1.3963 1.3963"/>
                <inertial pos="0 0 0.002" mass="0.001" diaginertia="1e-8 1e-8 1e-8"/>
                <geom name="yaw_pulley" type="cylinder" size="0.0026 0.0022" euler="1.5708 0 0"/>
                <site name="tooltip" pos="0 0 0.0102"/>
                <site name="grasp" pos="0 0 0.0075"/>
                <body name="jaw_1" gravcomp="1">
                  <joint name="jaw_1" class="psm_jaw" axis="0 1 0" range="0 0.5236"/>
                  <inertial pos="0.0005 0 0.005" mass="0.0005" diaginertia="5e-9 5e-9 1e-9"/>
                  <geom name="jaw_1" type="box" size="0.0009 0.0016 0.0048" pos="0.0009 0 0.0054" material="psm_jaw"/>
                </body>
                <body name="jaw_2" gravcomp="1">
                  <joint name="jaw_2" class="psm_jaw" axis="0 1 0" range="-0.5236 0"/>
                  <inertial pos="-0.0005 0 0.005" mass="0.0005" diaginertia="5e-9 5e-9 1e-9"/>
                  <geom name="jaw_2" type="box" size="0.0009 0.0016 0.0048" pos="-0.0009 0 0.0054" material="psm_jaw"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <!-- the two jaws open symmetrically: jaw_2 = -jaw_1 -->
    <joint name="jaw_coupling" joint1="jaw_2" joint2="jaw_1" polycoef="0 -1 0 0 0" solref="0.004 1"/>
  </equality>

  <actuator>
    <position name="outer_yaw" class="psm" joint="outer_yaw" ctrlrange="-1.5994 1.5994"/>
    <position name="outer_pitch" class="psm" joint="outer_pitch" ctrlrange="-0.9425 0.9425"/>
    <position name="insertion" class="psm_slide" joint="insertion" ctrlrange="0 0.24"/>
    <position name="roll" class="psm" joint="roll" ctrlrange="-3.0543 3.0543" kp="5"/>
    <position name="wrist_pitch" class="psm_wrist" joint="wrist_pitch" ctrlrange="-1.3963 1.3963"/>
    <position name="wrist_yaw" class="psm_wrist" joint="wrist_yaw" ctrlrange="-1.3963 1.3963"/>
    <position name="jaw" class="psm_jaw" joint="jaw_1" ctrlrange="0 0.5236"/>
  </actuator>
</mujoco>
