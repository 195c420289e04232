<!--
  Unitree Go2 for MJX: primitive collision geoms only, no meshes.

  Written for vln_jax from the robot's public numbers:
    * link offsets, joint axes and ranges, masses, CoMs and inertias, torque limits:
      Unitree's go2_description URDF (the same numbers MuJoCo Menagerie's unitree_go2 uses);
      calf + foot are merged here into one calf inertial (0.154 kg + 0.04 kg foot at the foot
      centre; parallel-axis theorem), so no jointless foot bodies are left for MJX to walk.
    * joint armature 0.01 kg m^2 and frictionloss 0.2 Nm: Menagerie unitree_go2/go2.xml.
    * PD gains kp = 35 Nm/rad, kd = 0.5 Nm s/rad: the gains of MuJoCo Playground's quadruped
      joystick recipe (Kp=35, Kd=0.5, sim_dt=0.004), which the locomotion policy follows. kd
      is the position actuator's kv; joints add a small passive damping of 0.1 Nm s/rad (a
      choice here, not a measured number; Menagerie uses 2).
    * With kp = 35 a target equal to the pose sags under the robot's weight, so the home
      keyframe's ctrl carries a gravity feed-forward (see the keyframe below).
  Integrator: Euler with eulerdamp disabled (what Menagerie's go2_mjx.xml and Playground
  use: MJX's cheapest step; explicit damping is stable here since dt*kd/I_eff < 0.2).

  Frames: trunk frame x forward, y left, z up. Robot collision geoms are spheres in group 3
  (feet contype 3, body contype 2, conaffinity 0 everywhere, so no self-collision); visual
  geoms are group 2 with contype = conaffinity = 0. A ray cast restricted to group 0 never
  sees the robot. The world adds the floor (conaffinity 3) and house boxes (conaffinity 2): feet touch
  both (a foot cannot step through a low box), body spheres touch both.
-->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.004" iterations="4" ls_iterations="6" integrator="Euler" cone="pyramidal"
    impratio="100">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <default class="go2">
      <joint type="hinge" axis="0 1 0" damping="0.1" armature="0.01" frictionloss="0.2"/>
      <geom contype="0" conaffinity="0" group="2" density="0" rgba="0.2 0.2 0.22 1"/>
      <site group="4" size="0.01"/>
      <position kp="35" kv="0.5" forcerange="-23.7 23.7"/>
      <default class="abduction">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
        <position ctrlrange="-1.0472 1.0472"/>
      </default>
      <default class="front_thigh">
        <joint range="-1.5708 3.4907"/>
        <position ctrlrange="-1.5708 3.4907"/>
      </default>
      <default class="rear_thigh">
        <joint range="-0.5236 4.5379"/>
        <position ctrlrange="-0.5236 4.5379"/>
      </default>
      <default class="knee">
        <joint range="-2.7227 -0.83776"/>
        <position ctrlrange="-2.7227 -0.83776" forcerange="-45.43 45.43"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="body_collision">
        <geom type="sphere" contype="2" conaffinity="0" condim="3" group="3" friction="0.6 0.02 0.01"
          rgba="0.9 0.3 0.3 0.4"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.022" pos="-0.002 0 -0.213" contype="3" conaffinity="0" condim="3"
          priority="1" friction="0.8 0.02 0.01" group="3" rgba="0.23 0.38 0.7 1"/>
        <site pos="-0.002 0 -0.213" size="0.005"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="trunk" pos="0 0 0.2883" childclass="go2">
      <freejoint name="root"/>
      <inertial pos="0.021112 0 -0.005366" mass="6.921"
        fullinertia="0.02448 0.098077 0.107 0.00012166 0.0014849 -3.12e-05"/>
      <!-- visual -->
      <geom name="trunk_visual" class="visual" type="box" size="0.1881 0.04675 0.057"/>
      <geom name="head_visual" class="visual" type="capsule" size="0.045 0.03" pos="0.285 0 0.005"
        quat="0.707107 0.707107 0 0"/>
      <!-- body collision: two trunk spheres and the head -->
      <geom name="trunk_front" class="body_collision" size="0.06" pos="0.12 0 0"/>
      <geom name="trunk_rear" class="body_collision" size="0.06" pos="-0.12 0 0"/>
      <geom name="head" class="body_collision" size="0.05" pos="0.285 0 0.0"/>
      <!-- sensors / cameras. Site frames: +x is the optical axis, +z up. The cameras of the same
           name follow MuJoCo's convention (look along their -z, +y up) for mujoco.Renderer. -->
      <site name="imu" pos="0 0 0"/>
      <site name="head_camera" pos="0.33 0 0.04"/>
      <site name="mast_camera" pos="0 0 0.5"/>
      <camera name="head_camera" pos="0.33 0 0.04" xyaxes="0 -1 0 0 0 1" fovy="60"/>
      <camera name="mast_camera" pos="0 0 0.5" xyaxes="0 -1 0 0 0 1" fovy="60"/>

      <!-- ================= front left ================= -->
      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial pos="-0.0054 0.00194 -0.000105" mass="0.678"
          fullinertia="0.00048 0.000884 0.000596 -3.01e-06 1.11e-06 -1.42e-06"/>
        <joint name="FL_hip_joint" class="abduction"/>
        <geom class="visual" type="capsule" size="0.046 0.02" pos="0 0.08 0" quat="0.707107 0.707107 0 0"/>
        <geom name="FL_hip_collision" class="body_collision" size="0.046" pos="0 0.08 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152"
            fullinertia="0.00584 0.0058 0.00103 8.72e-05 -0.000289 0.000808"/>
          <joint name="FL_thigh_joint" class="front_thigh"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="FL_knee" class="body_collision" size="0.025" pos="0 0 -0.213"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.00435 -0.000774 -0.135206" mass="0.194"
              fullinertia="0.00139458 0.00141551 4.34837e-05 5.09654e-07 1.47596e-07 1.1314e-05"/>
            <joint name="FL_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.2"/>
            <geom name="FL_foot" class="foot"/>
            <site name="FL_foot" class="foot"/>
          </body>
        </body>
      </body>

      <!-- ================= front right ================= -->
      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.00194 -0.000105" mass="0.678"
          fullinertia="0.00048 0.000884 0.000596 3.01e-06 1.11e-06 1.42e-06"/>
        <joint name="FR_hip_joint" class="abduction"/>
        <geom class="visual" type="capsule" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <geom name="FR_hip_collision" class="body_collision" size="0.046" pos="0 -0.08 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152"
            fullinertia="0.00584 0.0058 0.00103 -8.72e-05 -0.000289 -0.000808"/>
          <joint name="FR_thigh_joint" class="front_thigh"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="FR_knee" class="body_collision" size="0.025" pos="0 0 -0.213"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.00435 0.000774 -0.135206" mass="0.194"
              fullinertia="0.00139458 0.00141551 4.34837e-05 -5.09654e-07 1.47596e-07 -1.1314e-05"/>
            <joint name="FR_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.2"/>
            <geom name="FR_foot" class="foot"/>
            <site name="FR_foot" class="foot"/>
          </body>
        </body>
      </body>

      <!-- ================= rear left ================= -->
      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.00194 -0.000105" mass="0.678"
          fullinertia="0.00048 0.000884 0.000596 3.01e-06 -1.11e-06 -1.42e-06"/>
        <joint name="RL_hip_joint" class="abduction"/>
        <geom class="visual" type="capsule" size="0.046 0.02" pos="0 0.08 0" quat="0.707107 0.707107 0 0"/>
        <geom name="RL_hip_collision" class="body_collision" size="0.046" pos="0 0.08 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152"
            fullinertia="0.00584 0.0058 0.00103 8.72e-05 -0.000289 0.000808"/>
          <joint name="RL_thigh_joint" class="rear_thigh"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="RL_knee" class="body_collision" size="0.025" pos="0 0 -0.213"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.00435 -0.000774 -0.135206" mass="0.194"
              fullinertia="0.00139458 0.00141551 4.34837e-05 5.09654e-07 1.47596e-07 1.1314e-05"/>
            <joint name="RL_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.2"/>
            <geom name="RL_foot" class="foot"/>
            <site name="RL_foot" class="foot"/>
          </body>
        </body>
      </body>

      <!-- ================= rear right ================= -->
      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.00194 -0.000105" mass="0.678"
          fullinertia="0.00048 0.000884 0.000596 -3.01e-06 -1.11e-06 1.42e-06"/>
        <joint name="RR_hip_joint" class="abduction"/>
        <geom class="visual" type="capsule" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <geom name="RR_hip_collision" class="body_collision" size="0.046" pos="0 -0.08 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152"
            fullinertia="0.00584 0.0058 0.00103 -8.72e-05 -0.000289 -0.000808"/>
          <joint name="RR_thigh_joint" class="rear_thigh"/>
          <geom class="visual" type="capsule" size="0.017" fromto="0 0 0 0 0 -0.213"/>
          <geom name="RR_knee" class="body_collision" size="0.025" pos="0 0 -0.213"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.00435 0.000774 -0.135206" mass="0.194"
              fullinertia="0.00139458 0.00141551 4.34837e-05 -5.09654e-07 1.47596e-07 -1.1314e-05"/>
            <joint name="RR_calf_joint" class="knee"/>
            <geom class="visual" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.2"/>
            <geom name="RR_foot" class="foot"/>
            <site name="RR_foot" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="FL_hip" joint="FL_hip_joint" class="abduction"/>
    <position name="FL_thigh" joint="FL_thigh_joint" class="front_thigh"/>
    <position name="FL_calf" joint="FL_calf_joint" class="knee"/>
    <position name="FR_hip" joint="FR_hip_joint" class="abduction"/>
    <position name="FR_thigh" joint="FR_thigh_joint" class="front_thigh"/>
    <position name="FR_calf" joint="FR_calf_joint" class="knee"/>
    <position name="RL_hip" joint="RL_hip_joint" class="abduction"/>
    <position name="RL_thigh" joint="RL_thigh_joint" class="rear_thigh"/>
    <position name="RL_calf" joint="RL_calf_joint" class="knee"/>
    <position name="RR_hip" joint="RR_hip_joint" class="abduction"/>
    <position name="RR_thigh" joint="RR_thigh_joint" class="rear_thigh"/>
    <position name="RR_calf" joint="RR_calf_joint" class="knee"/>
  </actuator>

  <keyframe>
    <!-- home: joints (0, 0.9, -1.8) per leg, trunk level, feet on z = 0. ctrl = home joints plus the
         gravity feed-forward tau / kp that holds this pose at rest (vln_jax.world.robot.standing_ctrl). -->
    <key name="home" qpos="0 0 0.2883 1 0 0 0  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8"
      ctrl="-0.0710 0.9109 -1.6322  0.0710 0.9109 -1.6322  -0.0717 0.9109 -1.6311  0.0717 0.9109 -1.6311"/>
  </keyframe>
</mujoco>
