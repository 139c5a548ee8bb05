<!-- The paper's yaw axis alone, as a MuJoCo model: the built-in integrator's arm (encmc_cli.sim.arm) with its
     default parameters, for the test that the two engines agree. SI units throughout. -->
<mujoco model="encmc-yaw">
  <compiler angle="radian" autolimits="true"/>
  <!-- Euler is semi-implicit in MuJoCo (velocity first, then position), as the built-in integrator; the time
       step is set by the loop to Ts / arm.substeps. -->
  <option timestep="0.0005" integrator="Euler" gravity="0 0 -9.81"/>
  <custom>
    <!-- per joint, read by encmc_cli.robots.mujoco:
         friction_J: a1 a2 a3 a4 a5 of f = a1 θ + a2 atan(a3 ω + a4) + a5 (paper eq. (5)-(6)), applied each step
         nominal_J: J̄ [kg m^2], K̄ [N m/A] and Ḡ [N m], the datasheet values the controller is designed with;
           Ḡ cos θ is the gravity the plant side adds to its friction model f̂ (the reaction-force observer
           then reports the contact alone, not the link's weight)
         model_J: â1 … â5, the plant side's identified friction model f̂ of the joint (10 % below the truth)
         encoder_J: counts per joint revolution
         velocity_J: the joint's velocity limit [rad/s], which the plant side keeps it within (optional; MJCF has
           none). The motor's ctrlrange is its current limit [A]: the built-in arm's arm.current_limit and
           arm.velocity_limit (an assumption: the paper gives no rating) -->
    <numeric name="friction_yaw" data="2.0e-3 1.5e-3 20.0 0.05 -7.5e-5"/>
    <numeric name="nominal_yaw" data="4.1e-5 0.5 0"/>
    <numeric name="encoder_yaw" data="51200"/>
    <numeric name="velocity_yaw" data="10"/>
    <numeric name="model_yaw" data="1.8e-3 1.35e-3 18.0 0.045 -6.75e-5"/>
  </custom>
  <worldbody>
    <body name="yaw_link">
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <!-- J = 4.5e-5 kg m^2 about the joint axis, as the built-in arm's arm.J -->
      <inertial pos="0 0 0" mass="0.05" diaginertia="4.5e-5 4.5e-5 4.5e-5"/>
      <geom name="yaw_tip" type="capsule" fromto="0 0 0 0.1 0 0" size="0.005" mass="0" contype="1" conaffinity="1"/>
    </body>
    <!-- the block of a contact scenario: its face meets the link at yaw = 0 here, and its body is turned to
         environment.block_angle by encmc_cli.robots.mujoco; without a block angle it takes no contacts. A stiff
         block (the paper's aluminium) in MuJoCo's own terms: solref's time constant of 5 ms (ten time steps),
         critically damped; priority 1, so that its frictionless one-dimensional contact is the pair's (without it
         MuJoCo takes the larger condim and friction of the two geoms, and friction would hold the pitch link) -->
    <body name="block">
      <geom name="block" type="box" pos="0.075 0.025 0" size="0.03 0.02 0.03" contype="1" conaffinity="1"
            priority="1" condim="1" friction="0 0 0" solref="0.005 1" solimp="0.9 0.95 0.001"/>
    </body>
  </worldbody>
  <actuator>
    <!-- current in A to torque in N m: the motor's torque constant K (arm.K) -->
    <motor name="yaw" joint="yaw" gear="0.48" ctrllimited="true" ctrlrange="-0.2 0.2"/>
  </actuator>
</mujoco>
