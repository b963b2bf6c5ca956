<!--
  Franka Emika Panda, bare 7-DOF arm, written for erg_jax from the
  published numbers of erg_jax/law/robot.py:
    * frames: Franka's modified (Craig) DH table. Body i is the DH frame i:
      pos = (a_i, -d_i sin(alpha_i), d_i cos(alpha_i)), orientation RotX(alpha_i),
      hinge about its own z axis.
    * inertials: Gaz et al., RA-L 2019, feasible set (about the CoM, link axes,
      fullinertia = xx yy zz xy xz yz).
    * limits: Franka control_parameters (joint ranges, torques).
  No meshes. One capsule per link from joint point i to joint point i+1 (a
  sphere where the two points coincide), for pictures and distances; they
  never collide (contype = conaffinity = 0): this plant is contact-free.

  Not in this file, set from configuration by erg_jax.law.robot.load_mjmodel:
  the payload (a body "payload" is added at the flange), rotor inertia
  (armature), joint damping, joint friction. Joint ranges are written for
  reference with limited="false": the real arm's range is guarded by the
  governor (and by Franka's reflexes), and erg_jax measures range
  violations on the plant's trajectory instead of simulating hard stops.
  Torque limits are enforced by the actuators (ctrlrange saturation).
-->
<mujoco model="panda_erg_jax">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>

  <default>
    <joint type="hinge" axis="0 0 1" limited="false" armature="0" damping="0" frictionloss="0"/>
    <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.92 0.92 0.95 1"/>
    <motor ctrllimited="true" gear="1"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.05" rgba="0.3 0.3 0.35 1" group="0"/>
    <body name="link0">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <geom name="link0_geom" fromto="0 0 0 0 0 0.333" size="0.135"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1" range="-2.8973 2.8973"/>
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <geom name="link1_geom" type="sphere" size="0.135"/>
        <body name="link2" pos="0 0 0" euler="-1.5707963267948966 0 0">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <geom name="link2_geom" fromto="0 0 0 0 -0.316 0" size="0.110"/>
          <body name="link3" pos="0 -0.316 0" euler="1.5707963267948966 0 0">
            <joint name="joint3" range="-2.8973 2.8973"/>
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <geom name="link3_geom" fromto="0 0 0 0.0825 0 0" size="0.110"/>
            <body name="link4" pos="0.0825 0 0" euler="1.5707963267948966 0 0">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <geom name="link4_geom" fromto="0 0 0 -0.0825 0.384 0" size="0.086"/>
              <body name="link5" pos="-0.0825 0.384 0" euler="-1.5707963267948966 0 0">
                <joint name="joint5" range="-2.8973 2.8973"/>
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <geom name="link5_geom" type="sphere" size="0.086"/>
                <body name="link6" pos="0 0 0" euler="1.5707963267948966 0 0">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <geom name="link6_geom" fromto="0 0 0 0.088 0 0" size="0.085"/>
                  <body name="link7" pos="0.088 0 0" euler="1.5707963267948966 0 0">
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <geom name="link7_geom" fromto="0 0 0 0 0 0.107" size="0.112"/>
                    <site name="flange" pos="0 0 0.107" size="0.01"/>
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
    <motor name="tau1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="tau2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="tau3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="tau4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="tau5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="tau6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="tau7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
</mujoco>
