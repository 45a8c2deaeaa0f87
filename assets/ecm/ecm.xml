<!--
  ECM-like endoscope arm carrying the rendering camera and the endoscope's light.
  Frame: the model root sits at the endoscope port (its RCM); +z is the nominal viewing
  direction into the patient, +x the image's right.
  Chain: yaw (about y) -> pitch (about x) -> insertion (slide along z) -> roll (about z).
  The camera sits at the scope tip and looks along the shaft (0-degree scope).
-->
<mujoco model="ecm">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="ecm">
      <joint damping="0.05" armature="0.001"/>
      <geom contype="0" conaffinity="0" group="2" material="ecm_shaft"/>
      <position kp="80" dampratio="1" forcerange="-50 50"/>
      <site group="4" size="0.001"/>
      <default class="ecm_slide">
        <joint type="slide" damping="2" armature="0.05"/>
        <position kp="4000" dampratio="1" forcerange="-200 200"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="ecm_shaft" rgba="0.1 0.1 0.11 1" specular="0.5"/>
  </asset>

  <worldbody>
    <body name="yaw_link" childclass="ecm" gravcomp="1">
      <joint name="yaw" type="hinge" axis="0 1 0" range="-1.5708 1.5708"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="2e-4 2e-4 2e-4"/>
      <body name="pitch_link" gravcomp="1">
        <joint name="pitch" type="hinge" axis="1 0 0" range="-0.7854 1.1345"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="2e-4 2e-4 2e-4"/>
        <body name="scope" gravcomp="1">
          <!-- body origin = scope tip; insertion = its distance from the port -->
          <joint name="insertion" class="ecm_slide" axis="0 0 1" range="0 0.23"/>
          <inertial pos="0 0 -0.2" mass="0.15" diaginertia="2e-3 2e-3 1e-5"/>
          <body name="roll_link" gravcomp="1">
            <joint name="roll" type="hinge" axis="0 0 1" range="-1.5708 1.5708"/>
            <inertial pos="0 0 -0.2" mass="0.05" diaginertia="2e-4 2e-4 1e-5"/>
            <geom name="scope" type="cylinder" size="0.0044 0.2" pos="0 0 -0.2005"/>
            <!-- MuJoCo cameras look along their -z: xyaxes maps camera x to +x and camera y (image up) to -y -->
            <camera name="endoscope" pos="0 0 0" xyaxes="1 0 0 0 -1 0" fovy="60"/>
            <light name="scope_light" mode="fixed" type="spot" pos="0 0 -0.002" dir="0 0 1"
                   cutoff="70" exponent="2" diffuse="0.9 0.88 0.85" specular="0.3 0.3 0.3"
                   attenuation="1 0 0" castshadow="false"/>
            <site name="tip" pos="0 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="yaw" class="ecm" joint="yaw" ctrlrange="-1.5708 1.5708"/>
    <position name="pitch" class="ecm" joint="pitch" ctrlrange="-0.7854 1.1345"/>
    <position name="insertion" class="ecm_slide" joint="insertion" ctrlrange="0 0.23"/>
    <position name="roll" class="ecm" joint="roll" ctrlrange="-1.5708 1.5708"/>
  </actuator>
</mujoco>
