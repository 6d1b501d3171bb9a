<!--
  thor_lite: a 59 kg, 21-DoF humanoid sized after THOR, written for dcmjax.
  Floating pelvis, a torso (arms and head lumped in) on a 3-DoF waist, two 6-DoF
  legs, 20 x 10 cm feet that touch the floor at their four corners only.
  Units: m, kg, s, rad, N, N*m. Numbers and their reasons: README.md here.
-->
<mujoco model="thor_lite">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>

  <!-- MJX-oriented: explicit Euler without implicit damping, Newton with few
       iterations, pyramidal cones. See README.md. -->
  <option timestep="0.004" integrator="Euler" solver="Newton" cone="pyramidal"
          iterations="4" ls_iterations="8" tolerance="1e-8" ls_tolerance="0.01">
    <flag eulerdamp="disable"/>
  </option>

  <statistic center="0 0 0.9" extent="1.8" meansize="0.1"/>

  <visual>
    <global offwidth="1280" offheight="720" elevation="-15" azimuth="135"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.15 0.2 0.25" rgb2="0.25 0.3 0.35"/>
    <material name="grid" texture="grid" texrepeat="8 8" texuniform="true"/>
    <material name="shell" rgba="0.55 0.6 0.7 1"/>
    <material name="link" rgba="0.3 0.35 0.45 1"/>
    <material name="sole" rgba="0.15 0.15 0.15 1"/>
    <material name="contact" rgba="0.9 0.3 0.2 1"/>
  </asset>

  <default>
    <!-- Every geom is visual only; the feet touch the floor through the
         explicit <contact><pair> entries below. -->
    <geom contype="0" conaffinity="0" material="link"/>
    <site size="0.006" rgba="0.2 0.8 0.2 1" group="3"/>
    <motor ctrllimited="true"/>
    <default class="hip">
      <joint damping="1.0" armature="0.1"/>
    </default>
    <default class="knee">
      <joint damping="1.0" armature="0.1" range="0 2.4"/>
    </default>
    <default class="waist">
      <joint damping="1.0" armature="0.1"/>
    </default>
    <default class="ankle">
      <joint damping="0.5" armature="0.05"/>
    </default>
    <default class="corner">
      <geom type="sphere" size="0.005" material="contact" group="3"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid"/>

    <!-- Nominal stance (keyframe "stand"): feet centres at (0, +-0.076), hips
         over the ankles, hip pitch -0.579, knee 1.158, ankle pitch -0.579. -->
    <body name="pelvis" pos="-0.02 0 0.89597">
      <freejoint name="root"/>
      <!-- 8 kg, box 0.18 x 0.28 x 0.14 m -->
      <inertial pos="0 0 0" mass="8.0" diaginertia="0.0653 0.0347 0.0739"/>
      <geom name="pelvis" type="box" size="0.09 0.14 0.07" material="shell"/>
      <site name="pelvis" pos="0 0 0"/>

      <!-- Torso: trunk, arms and head lumped, 29 kg, box 0.25 x 0.45 x 0.6 m, on a
           waist of three hinges at its base (yaw, then pitch, then roll): the upper
           body whose rotation makes the centroidal moment (the CMP - CoP offset). -->
      <body name="torso" pos="0 0 0.08">
        <joint name="waist_yaw" class="waist" axis="0 0 1" range="-0.5 0.5"/>
        <joint name="waist_pitch" class="waist" axis="0 1 0" range="-0.5 0.5"/>
        <joint name="waist_roll" class="waist" axis="1 0 0" range="-0.4 0.4"/>
        <inertial pos="-0.0178 0 0.29" mass="29.0" diaginertia="1.359 1.021 0.640"/>
        <geom name="torso" type="box" pos="0 0 0.3" size="0.125 0.16 0.3" material="shell"/>
        <geom name="head" type="sphere" pos="0 0 0.7" size="0.1" material="shell"/>
        <geom name="left_arm" type="capsule" fromto="0 0.21 0.55 0 0.21 0.05" size="0.045"/>
        <geom name="right_arm" type="capsule" fromto="0 -0.21 0.55 0 -0.21 0.05" size="0.045"/>
      </body>

      <!-- Left leg -->
      <body name="left_hip_yaw_link" pos="0 0.076 -0.08">
        <joint name="left_hip_yaw" class="hip" axis="0 0 1" range="-0.7 0.7"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.0015 0.0015 0.0012"/>
        <geom type="cylinder" size="0.05 0.04"/>
        <body name="left_hip_roll_link">
          <joint name="left_hip_roll" class="hip" axis="1 0 0" range="-0.35 0.6"/>
          <inertial pos="0 0 0" mass="1.5" diaginertia="0.002 0.002 0.002"/>
          <geom type="cylinder" size="0.05 0.05" zaxis="1 0 0"/>
          <body name="left_thigh">
            <joint name="left_hip_pitch" class="hip" axis="0 1 0" range="-1.8 0.6"/>
            <!-- 4.5 kg rod, 0.44 m long, radius 0.06 m -->
            <inertial pos="0 0 -0.19" mass="4.5" diaginertia="0.0767 0.0767 0.0081"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.44" size="0.055"/>
            <body name="left_shank" pos="0 0 -0.44">
              <joint name="left_knee" class="knee" axis="0 1 0"/>
              <!-- 2.5 kg rod, 0.44 m long, radius 0.05 m -->
              <inertial pos="0 0 -0.18" mass="2.5" diaginertia="0.0418 0.0418 0.0031"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.44" size="0.045"/>
              <body name="left_ankle_link" pos="0 0 -0.44">
                <joint name="left_ankle_pitch" class="ankle" axis="0 1 0" range="-1.2 1.2"/>
                <inertial pos="0 0 0" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
                <body name="left_foot">
                  <joint name="left_ankle_roll" class="ankle" axis="1 0 0" range="-0.4 0.4"/>
                  <!-- 1.2 kg, box 0.2 x 0.1 x 0.04 m; sole 0.08 m below the ankle axes,
                       sole centre 0.02 m ahead of them -->
                  <inertial pos="0.02 0 -0.05" mass="1.2" diaginertia="0.00116 0.00416 0.005"/>
                  <geom name="left_sole" type="box" pos="0.02 0 -0.065" size="0.1 0.05 0.015" material="sole"/>
                  <site name="left_foot" pos="0.02 0 -0.08"/>
                  <!-- corners counter-clockwise from the back right (dcmjax.polygon.rectangle order) -->
                  <site name="left_foot_corner_0" pos="-0.08 -0.05 -0.08"/>
                  <site name="left_foot_corner_1" pos="0.12 -0.05 -0.08"/>
                  <site name="left_foot_corner_2" pos="0.12 0.05 -0.08"/>
                  <site name="left_foot_corner_3" pos="-0.08 0.05 -0.08"/>
                  <geom name="left_foot_contact_0" class="corner" pos="-0.08 -0.05 -0.075"/>
                  <geom name="left_foot_contact_1" class="corner" pos="0.12 -0.05 -0.075"/>
                  <geom name="left_foot_contact_2" class="corner" pos="0.12 0.05 -0.075"/>
                  <geom name="left_foot_contact_3" class="corner" pos="-0.08 0.05 -0.075"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- Right leg: the left mirrored in y (hip roll range mirrored) -->
      <body name="right_hip_yaw_link" pos="0 -0.076 -0.08">
        <joint name="right_hip_yaw" class="hip" axis="0 0 1" range="-0.7 0.7"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.0015 0.0015 0.0012"/>
        <geom type="cylinder" size="0.05 0.04"/>
        <body name="right_hip_roll_link">
          <joint name="right_hip_roll" class="hip" axis="1 0 0" range="-0.6 0.35"/>
          <inertial pos="0 0 0" mass="1.5" diaginertia="0.002 0.002 0.002"/>
          <geom type="cylinder" size="0.05 0.05" zaxis="1 0 0"/>
          <body name="right_thigh">
            <joint name="right_hip_pitch" class="hip" axis="0 1 0" range="-1.8 0.6"/>
            <inertial pos="0 0 -0.19" mass="4.5" diaginertia="0.0767 0.0767 0.0081"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.44" size="0.055"/>
            <body name="right_shank" pos="0 0 -0.44">
              <joint name="right_knee" class="knee" axis="0 1 0"/>
              <inertial pos="0 0 -0.18" mass="2.5" diaginertia="0.0418 0.0418 0.0031"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.44" size="0.045"/>
              <body name="right_ankle_link" pos="0 0 -0.44">
                <joint name="right_ankle_pitch" class="ankle" axis="0 1 0" range="-1.2 1.2"/>
                <inertial pos="0 0 0" mass="0.3" diaginertia="0.0003 0.0003 0.0003"/>
                <body name="right_foot">
                  <joint name="right_ankle_roll" class="ankle" axis="1 0 0" range="-0.4 0.4"/>
                  <inertial pos="0.02 0 -0.05" mass="1.2" diaginertia="0.00116 0.00416 0.005"/>
                  <geom name="right_sole" type="box" pos="0.02 0 -0.065" size="0.1 0.05 0.015" material="sole"/>
                  <site name="right_foot" pos="0.02 0 -0.08"/>
                  <site name="right_foot_corner_0" pos="-0.08 -0.05 -0.08"/>
                  <site name="right_foot_corner_1" pos="0.12 -0.05 -0.08"/>
                  <site name="right_foot_corner_2" pos="0.12 0.05 -0.08"/>
                  <site name="right_foot_corner_3" pos="-0.08 0.05 -0.08"/>
                  <geom name="right_foot_contact_0" class="corner" pos="-0.08 -0.05 -0.075"/>
                  <geom name="right_foot_contact_1" class="corner" pos="0.12 -0.05 -0.075"/>
                  <geom name="right_foot_contact_2" class="corner" pos="0.12 0.05 -0.075"/>
                  <geom name="right_foot_contact_3" class="corner" pos="-0.08 0.05 -0.075"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- The only collisions: 8 foot corners against the floor, condim 3, friction 1. -->
  <contact>
    <pair geom1="floor" geom2="left_foot_contact_0" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="left_foot_contact_1" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="left_foot_contact_2" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="left_foot_contact_3" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="right_foot_contact_0" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="right_foot_contact_1" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="right_foot_contact_2" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="right_foot_contact_3" condim="3" friction="1 1 0.005 0.0001 0.0001"/>
  </contact>

  <!-- Torque motors, gear 1, ctrl in N*m; limits in README.md. -->
  <actuator>
    <motor name="left_hip_yaw" joint="left_hip_yaw" ctrlrange="-120 120"/>
    <motor name="left_hip_roll" joint="left_hip_roll" ctrlrange="-200 200"/>
    <motor name="left_hip_pitch" joint="left_hip_pitch" ctrlrange="-200 200"/>
    <motor name="left_knee" joint="left_knee" ctrlrange="-250 250"/>
    <motor name="left_ankle_pitch" joint="left_ankle_pitch" ctrlrange="-150 150"/>
    <motor name="left_ankle_roll" joint="left_ankle_roll" ctrlrange="-100 100"/>
    <motor name="right_hip_yaw" joint="right_hip_yaw" ctrlrange="-120 120"/>
    <motor name="right_hip_roll" joint="right_hip_roll" ctrlrange="-200 200"/>
    <motor name="right_hip_pitch" joint="right_hip_pitch" ctrlrange="-200 200"/>
    <motor name="right_knee" joint="right_knee" ctrlrange="-250 250"/>
    <motor name="right_ankle_pitch" joint="right_ankle_pitch" ctrlrange="-150 150"/>
    <motor name="right_ankle_roll" joint="right_ankle_roll" ctrlrange="-100 100"/>
    <motor name="waist_yaw" joint="waist_yaw" ctrlrange="-150 150"/>
    <motor name="waist_pitch" joint="waist_pitch" ctrlrange="-250 250"/>
    <motor name="waist_roll" joint="waist_roll" ctrlrange="-250 250"/>
  </actuator>

  <keyframe>
    <!-- qpos: pelvis xyz, pelvis quat (w x y z), waist yaw, pitch, roll, then per
         leg hip yaw, hip roll, hip pitch, knee, ankle pitch, ankle roll (left, then
         right). -->
    <key name="stand"
         qpos="-0.02 0 0.89597 1 0 0 0
               0 0 0
               0 0 -0.579 1.158 -0.579 0
               0 0 -0.579 1.158 -0.579 0"/>
  </keyframe>
</mujoco>
