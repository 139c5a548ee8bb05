<!-- The paper's arm with both of its axes (sec. 4: a yaw and a pitch axis; its experiments move yaw only).
     The pitch link carries its weight at 6 cm, so gravity loads pitch with up to 0.012 N m, and the yaw axis's
     inertia changes with the pitch angle (coupling): both are disturbances the DOB of each joint absorbs.
     SI units throughout. -->
<mujoco model="encmc-yaw-pitch">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0005" integrator="Euler" gravity="0 0 -9.81"/>
  <custom>
    <!-- per joint, read by encmc_cli.robots.mujoco (see yaw.xml for the meaning). The yaw axis's inertia runs
         from 4.6e-5 (pitch link vertical) to 1.27e-4 kg m^2 (horizontal); its J̄ is near the low end, because a
         J̄ above the true inertia drives the DOB loop unstable at Ts = 20 ms (seen with J̄ = 1.2e-4: an
         oscillation at half the sampling rate once the pitch link hung down). The pitch link's weight Ḡ is
         identified, not a datasheet value: K̄ times the current that holds the link horizontal at rest (a static
         test; 0.01226 N m here, the true m g r = 0.01177 N m seen through K̄ / K = 0.5 / 0.48), taken 1.3 % low
         for the test's error. In these units the reaction-force observer's K̄ i - Ḡ cos θ is zero at rest, so the
         link's weight is neither a sag at the start nor a phantom force (a weight of 0.0106, m g r 10 % low as
         the friction models are, gave 0.14 rad of sag in 0.1 s and a bias of 1.6 mN m) -->
    <numeric name="friction_yaw" data="2.0e-3 1.5e-3 20.0 0.05 -7.5e-5"/>
    <numeric name="nominal_yaw" data="5.0e-5 0.5 0"/>
    <numeric name="encoder_yaw" data="51200"/>
    <numeric name="velocity_yaw" data="10"/>
    <numeric name="model_yaw" data="1.8e-3 1.35e-3 18.0 0.045 -6.75e-5"/>
    <numeric name="friction_pitch" data="0 1.2e-3 20.0 0.0 0"/>
    <numeric name="nominal_pitch" data="8.0e-5 0.5 0.0121"/>
    <numeric name="encoder_pitch" data="51200"/>
    <numeric name="velocity_pitch" data="10"/>
    <numeric name="model_pitch" data="0 1.08e-3 18.0 0 0"/>
  </custom>
  <worldbody>
    <body name="yaw_link">
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="4.5e-5 4.5e-5 4.5e-5"/>
      <body name="pitch_link" pos="0 0 0.03">
        <!-- pitch about the link's y axis: at θ_pitch = 0 the link is horizontal, gravity pulls it down -->
        <joint name="pitch" type="hinge" axis="0 -1 0"/>
        <inertial pos="0.06 0 0" mass="0.02" diaginertia="1.0e-6 1.0e-5 1.0e-5"/>
        <geom name="pitch_tip" type="capsule" fromto="0 0 0 0.1 0 0" size="0.005" mass="0" contype="1"
              conaffinity="1"/>
      </body>
    </body>
    <!-- the block of a contact scenario: its face meets the link at yaw = 0 here, and its body is turned to
         environment.block_angle by encmc_cli.robots.mujoco; without a block angle it takes no contacts. A stiff
         block (the paper's aluminium) in MuJoCo's own terms: solref's time constant of 5 ms (ten time steps),
         critically damped; priority 1, so that its frictionless one-dimensional contact is the pair's (without it
         MuJoCo takes the larger condim and friction of the two geoms, and friction would hold the pitch link) -->
    <body name="block">
      <geom name="block" type="box" pos="0.075 0.025 0.03" size="0.03 0.02 0.03" contype="1" conaffinity="1"
            priority="1" condim="1" friction="0 0 0" solref="0.005 1" solimp="0.9 0.95 0.001"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="yaw" joint="yaw" gear="0.48" ctrllimited="true" ctrlrange="-0.2 0.2"/>
    <motor name="pitch" joint="pitch" gear="0.48" ctrllimited="true" ctrlrange="-0.2 0.2"/>
  </actuator>
</mujoco>
