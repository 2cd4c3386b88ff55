<!--
  desk6: a 6-DOF desktop arm on hobby servos.

  The body chain follows the standard Denavit-Hartenberg table exactly, so the
  model and the table cannot drift apart:  body i+1 sits at (a_i, 0, d_i) in
  body i with orientation Rx(alpha_i), and joint i turns about body i's z axis.

      i   d [m]   a [m]   alpha [rad]
      1   0.100   0       pi/2
      2   0       0.200   0
      3   0       0.200   0
      4   0.150   0       pi/2
      5   0       0       -pi/2
      6   0.080   0       0

  Servos are MuJoCo position actuators: finite stiffness (kp), a torque limit
  (forcerange, the servo's stall torque) and viscous joint damping, which caps
  the no-load speed at about forcerange / damping.  Armature stands for the
  rotor inertia seen through the gearbox.  Link geometry is visual only
  (contype 0): armd does not plan around collisions yet.
-->
<mujoco model="desk6">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <joint axis="0 0 1" armature="0.004"/>
    <geom type="capsule" size="0.018" contype="0" conaffinity="0" rgba="0.85 0.85 0.88 1"/>
    <site size="0.008" rgba="1 0.3 0.1 1"/>
    <default class="big_servo">
      <!-- a 25 kg.cm (2.5 N.m) class servo -->
      <joint damping="0.3"/>
      <position kp="500" kv="3" forcerange="-2.5 2.5" inheritrange="1"/>
    </default>
    <default class="small_servo">
      <!-- an 11 kg.cm (1.1 N.m) class servo -->
      <joint damping="0.12" armature="0.002"/>
      <position kp="150" kv="0.6" forcerange="-1.1 1.1" inheritrange="1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" rgba="0.3 0.32 0.35 1"/>
    <geom name="base" type="cylinder" size="0.06 0.02" pos="0 0 0.02" rgba="0.2 0.2 0.22 1"/>

    <body name="link1">
      <joint name="j1" class="big_servo" range="-2.356 2.356"/>
      <inertial pos="0 0 0.06" mass="0.15" diaginertia="0.0002 0.0002 0.0001"/>
      <geom fromto="0 0 0.03 0 0 0.1" size="0.03"/>

      <body name="link2" pos="0 0 0.1" quat="0.70710678 0.70710678 0 0">
        <joint name="j2" class="big_servo" range="-0.35 2.8"/>
        <inertial pos="0.1 0 0" mass="0.12" diaginertia="0.00005 0.0005 0.0005"/>
        <geom fromto="0 0 0 0.2 0 0"/>

        <body name="link3" pos="0.2 0 0">
          <joint name="j3" class="big_servo" range="-2.6 0.35"/>
          <inertial pos="0.1 0 0" mass="0.1" diaginertia="0.00004 0.0004 0.0004"/>
          <geom fromto="0 0 0 0.2 0 0" size="0.015"/>

          <body name="link4" pos="0.2 0 0">
            <joint name="j4" class="small_servo" range="-2.356 2.356"/>
            <inertial pos="0 0 0.075" mass="0.06" diaginertia="0.0001 0.0001 0.00002"/>
            <geom fromto="0 0 0 0 0 0.15" size="0.014"/>

            <body name="link5" pos="0 0 0.15" quat="0.70710678 0.70710678 0 0">
              <joint name="j5" class="small_servo" range="-2.356 2.356"/>
              <inertial pos="0 0 0" mass="0.05" diaginertia="0.00002 0.00002 0.00002"/>
              <geom type="sphere" size="0.02"/>

              <body name="link6" quat="0.70710678 -0.70710678 0 0">
                <joint name="j6" class="small_servo" range="-2.356 2.356"/>
                <inertial pos="0 0 0.04" mass="0.04" diaginertia="0.00002 0.00002 0.00001"/>
                <geom fromto="0 0 0 0 0 0.07" size="0.012" rgba="0.9 0.55 0.1 1"/>
                <site name="tool" pos="0 0 0.08"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="j1" joint="j1" class="big_servo"/>
    <position name="j2" joint="j2" class="big_servo"/>
    <position name="j3" joint="j3" class="big_servo"/>
    <position name="j4" joint="j4" class="small_servo"/>
    <position name="j5" joint="j5" class="small_servo"/>
    <position name="j6" joint="j6" class="small_servo"/>
  </actuator>
</mujoco>
