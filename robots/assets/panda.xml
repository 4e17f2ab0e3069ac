<!--
  Franka Emika Panda (7 joints) with the PA-10's tool: a pushing rod, a force-torque sensor on the
  flange and an RGB-D camera on the end effector (the same bodies, sites and names as pa10.xml, so
  that the rest of the code finds them; no Franka Hand). Written for this project from Franka's
  published numbers and one published identification; not derived from another project's model
  files.

  Kinematics: Franka's Denavit-Hartenberg parameters of the Panda in Craig's (modified) convention
  (Franka Emika, "Robot and interface specifications", frankaemika.github.io/docs/control_parameters.html):
      joint   a [m]     d [m]    alpha
      1       0         0.333    0
      2       0         0        -pi/2
      3       0         0.316    pi/2
      4       0.0825    0        pi/2
      5       -0.0825   0.384    -pi/2
      6       0         0        pi/2
      7       0.088     0        pi/2
      flange  0         0.107    0
  Frame k = frame k-1 Rx(alpha_k) Tx(a_k) Rz(q_k) Tz(d_k); body k carries joint k about its z axis
  and sits at (a_k, 0, 0) + Rx(alpha_k) (0, 0, d_k) turned by Rx(alpha_k) in its parent, so the
  joint angles are Franka's (libfranka's, all theta offsets 0) and the base frame is `panda_link0`.
  Joint names: those of franka_ros (panda_joint1 ... panda_joint7).
  Joint ranges (rad), joint speed limits (rad/s) and joint torques (N m), the same specifications:
      q_min  -2.8973 -1.7628 -2.8973 -3.0718 -2.8973 -0.0175 -2.8973
      q_max   2.8973  1.7628  2.8973 -0.0698  2.8973  3.7525  2.8973
      dq_max  2.1750  2.1750  2.1750  2.1750  2.6100  2.6100  2.6100
      tau_max 87      87      87      87      12      12      12
  Masses: the link masses and centres of mass that Gaz, Cognetti, Oliva, Robuffo Giordano and De
  Luca identified ("Dynamic identification of the Franka Emika Panda robot with retrieval of
  feasible parameters using penalty-based optimization", IEEE RA-L 4(4), 2019; Franka publishes no
  dynamic parameters of its own): 4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555,
  0.735522 kg; the static base holds the rest of the specifications' approx. 18 kg. Inertias: rough
  uniform values (not the identified ones; the links are gravity compensated). The position
  servos' gains are this model's, not Franka's (its joint impedance controller is not modelled).

  Collision: only the rod collides (with objects, not the table); the links are visual capsules
  (group 1), which both MJX collision and mjx.ray support (MJX has no cylinder-box collision).
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" iterations="6" ls_iterations="8" integrator="implicitfast"/>
  <asset>
    <material name="arm" rgba="0.92 0.93 0.93 1"/>
    <material name="joint" rgba="0.25 0.25 0.25 1"/>
    <material name="rod" rgba="0.15 0.15 0.15 1"/>
  </asset>
  <default>
    <default class="panda">
      <joint damping="8" armature="0.3" frictionloss="0"/>
      <position kp="900" kv="60" forcerange="-87 87"/>
      <geom contype="0" conaffinity="0" group="1" material="arm"/>
      <default class="panda_wrist">
        <position kp="250" kv="18" forcerange="-12 12"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" childclass="panda">
      <inertial pos="-0.04 0 0.05" mass="1.937868" diaginertia="0.004 0.004 0.004"/>
      <geom name="base_geom" type="capsule" fromto="0 0 0.0 0 0 0.14" size="0.07" material="joint"/>
      <body name="panda_link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" diaginertia="0.03 0.03 0.01"/>
        <joint name="panda_joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom name="link1_geom" type="capsule" fromto="0 0 -0.19 0 0 0" size="0.06"/>
        <body name="panda_link2" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" diaginertia="0.008 0.008 0.003"/>
          <joint name="panda_joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom name="link2_geom" type="capsule" fromto="0 0 0 0 -0.316 0" size="0.06"/>
          <body name="panda_link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" diaginertia="0.02 0.02 0.008"/>
            <joint name="panda_joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom name="link3_geom" type="capsule" fromto="0 0 -0.08 0.0825 0 0" size="0.055"/>
            <body name="panda_link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" diaginertia="0.02 0.02 0.008"/>
              <joint name="panda_joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom name="link4_geom" type="capsule" fromto="0 0 0 -0.0825 0.384 0" size="0.055"/>
              <body name="panda_link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" diaginertia="0.01 0.01 0.004"/>
                <joint name="panda_joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom name="link5_geom" type="capsule" fromto="0 0 -0.2 0 0 0" size="0.05"/>
                <body name="panda_link6" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" diaginertia="0.004 0.004 0.004"/>
                  <joint name="panda_joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom name="link6_geom" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" material="joint"/>
                  <body name="panda_link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" diaginertia="0.002 0.002 0.002"/>
                    <joint name="panda_joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom name="link7_geom" type="capsule" fromto="0 0 0 0 0 0.08" size="0.04"/>
                    <site name="flange" pos="0 0 0.107" size="0.01"/>
                    <body name="tool" pos="0 0 0.107" gravcomp="1">
                      <inertial pos="0 0 0.05" mass="0.4" diaginertia="0.001 0.001 0.0005"/>
                      <site name="ft_site" pos="0 0 0" size="0.012"/>
                      <geom name="ft_geom" type="box" size="0.04 0.04 0.015" pos="0 0 0.015" material="joint"/>
                      <geom name="rod_geom" type="capsule" fromto="0 0 0.03 0 0 0.2" size="0.01" material="rod"
                            contype="1" conaffinity="0" group="2" friction="0.3 0.005 0.0001"/>
                      <site name="rod_tip" pos="0 0 0.21" size="0.008"/>
                      <geom name="camera_geom" type="box" size="0.02 0.05 0.015" pos="0.07 0 0.02" material="rod"/>
                      <site name="camera_site" pos="0.07 0 0.04" size="0.005"/>
                      <camera name="ee_camera" pos="0.07 0 0.04" xyaxes="0 1 0 1 0 0" fovy="58"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="act1" joint="panda_joint1" class="panda"/>
    <position name="act2" joint="panda_joint2" class="panda"/>
    <position name="act3" joint="panda_joint3" class="panda"/>
    <position name="act4" joint="panda_joint4" class="panda"/>
    <position name="act5" joint="panda_joint5" class="panda_wrist"/>
    <position name="act6" joint="panda_joint6" class="panda_wrist"/>
    <position name="act7" joint="panda_joint7" class="panda_wrist"/>
  </actuator>
  <sensor>
    <force name="ft_force" site="ft_site"/>
    <torque name="ft_torque" site="ft_site"/>
  </sensor>
  <custom>
    <!-- robots/description.py: joint speed limits (rad/s, Franka's "Robot and interface
         specifications") and the rest posture (rad): the rod pointing down in front of the robot
         over the table, elbow up; IK starts there and its null-space term pulls towards it. -->
    <numeric name="arm_speed_limits" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
    <numeric name="arm_rest_posture" data="0.0 0.1284 0.0 -1.7788 0.0 1.9071 0.7854"/>
  </custom>
</mujoco>
