<!-- A six-joint industrial arm with its whole dynamics: the Universal Robots UR5e, from its published parameters,
     with primitive geometry (no meshes). SI units throughout.

     Sources (Universal Robots' own publications):
     - "DH parameters for calculations of kinematics and dynamics" (universal-robots.com, articles, UR5e): link
       lengths d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m; link masses 3.761,
       8.058, 2.846, 1.37, 1.3, 0.365 kg and their centres of mass. The bodies below follow UR's own joint frames
       (the chain of its ROS description): at zero angles the arm stretches out horizontally along +x.
     - "Max joint torques" (universal-robots.com, articles): 150 N m for the size-3 joints (base, shoulder,
       elbow), 28 N m for the size-1 wrists; the UR5e datasheet: 180 deg/s on every joint, ±360 deg of range
       (the elbow's ±180 deg here keeps the links from folding through each other).
     Assumptions (UR publishes none of these): the links' inertia tensors, those of solid cylinders of the links'
     lengths and masses about their centres of mass; the motors' armature (rotor inertia through a 101:1 gear),
     0.1 kg m^2 (size 3) and 0.04 kg m^2 (size 1); the torque constants through the gear, 12 and 4.5 N m/A, the
     current limits 12.5 and 6.2 A (their product the rated torque); the friction (Coulomb-like, 2 and 0.5 N m)
     and an encoder of 2^20 counts per revolution.

     encmc_arm_model: the plant side models this arm whole (encmc_cli.robots.mujoco.MujocoArmModel): its own copy
     of this model gives each joint's gravity and coupling torques at the measured state, which enter as
     feedforward, and each joint's J̄ is its inertia at the start pose, M(0)'s diagonal; nominal_J gives J̄ and Ḡ as
     0 (from the model) and K̄, the datasheet's torque constant (4 % above the true gear, as the paper's arm's). -->
<mujoco model="encmc-ur5e">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0005" integrator="Euler" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" armature="0.1"/>
    <geom contype="0" conaffinity="0"/>
    <default class="size1">
      <joint armature="0.04"/>
    </default>
  </default>
  <custom>
    <numeric name="encmc_arm_model" data="1"/>
    <numeric name="friction_shoulder_pan" data="0 2.0 20.0 0 0"/>
    <numeric name="model_shoulder_pan" data="0 1.8 18.0 0 0"/>
    <numeric name="nominal_shoulder_pan" data="0 12.5 0"/>
    <numeric name="encoder_shoulder_pan" data="1048576"/>
    <numeric name="velocity_shoulder_pan" data="3.14"/>
    <numeric name="friction_shoulder_lift" data="0 2.0 20.0 0 0"/>
    <numeric name="model_shoulder_lift" data="0 1.8 18.0 0 0"/>
    <numeric name="nominal_shoulder_lift" data="0 12.5 0"/>
    <numeric name="encoder_shoulder_lift" data="1048576"/>
    <numeric name="velocity_shoulder_lift" data="3.14"/>
    <numeric name="friction_elbow" data="0 2.0 20.0 0 0"/>
    <numeric name="model_elbow" data="0 1.8 18.0 0 0"/>
    <numeric name="nominal_elbow" data="0 12.5 0"/>
    <numeric name="encoder_elbow" data="1048576"/>
    <numeric name="velocity_elbow" data="3.14"/>
    <numeric name="friction_wrist_1" data="0 0.5 20.0 0 0"/>
    <numeric name="model_wrist_1" data="0 0.45 18.0 0 0"/>
    <numeric name="nominal_wrist_1" data="0 4.67 0"/>
    <numeric name="encoder_wrist_1" data="1048576"/>
    <numeric name="velocity_wrist_1" data="3.14"/>
    <numeric name="friction_wrist_2" data="0 0.5 20.0 0 0"/>
    <numeric name="model_wrist_2" data="0 0.45 18.0 0 0"/>
    <numeric name="nominal_wrist_2" data="0 4.67 0"/>
    <numeric name="encoder_wrist_2" data="1048576"/>
    <numeric name="velocity_wrist_2" data="3.14"/>
    <numeric name="friction_wrist_3" data="0 0.5 20.0 0 0"/>
    <numeric name="model_wrist_3" data="0 0.45 18.0 0 0"/>
    <numeric name="nominal_wrist_3" data="0 4.67 0"/>
    <numeric name="encoder_wrist_3" data="1048576"/>
    <numeric name="velocity_wrist_3" data="3.14"/>
  </custom>
  <worldbody>
    <geom name="base" type="cylinder" pos="0 0 0.05" size="0.075 0.05"/>
    <body name="shoulder_link" pos="0 0 0.1625">
      <joint name="shoulder_pan" axis="0 0 1" range="-6.2832 6.2832"/>
      <inertial pos="0 -0.02561 0.00193" mass="3.761" diaginertia="0.0104 0.0104 0.0068"/>
      <geom type="cylinder" size="0.06 0.075"/>
      <body name="upper_arm_link" pos="0 0.138 0" quat="0.7071068 0 0.7071068 0">
        <joint name="shoulder_lift" axis="0 1 0" range="-6.2832 6.2832"/>
        <inertial pos="0 0 0.2125" mass="8.058" diaginertia="0.127 0.127 0.0117"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.425" size="0.054"/>
        <body name="forearm_link" pos="0 -0.131 0.425">
          <joint name="elbow" axis="0 1 0" range="-3.1416 3.1416"/>
          <inertial pos="0 0 0.15" mass="2.846" diaginertia="0.0376 0.0376 0.00228"/>
          <!-- the link that meets the block of a contact scenario -->
          <geom name="forearm" type="capsule" fromto="0 0 0 0 0 0.3922" size="0.04" contype="1" conaffinity="1"/>
          <body name="wrist_1_link" pos="0 0 0.3922" quat="0.7071068 0 0.7071068 0">
            <joint name="wrist_1" class="size1" axis="0 1 0" range="-6.2832 6.2832"/>
            <inertial pos="0 0.127 0" mass="1.37" diaginertia="0.0022 0.0011 0.0022"/>
            <geom type="cylinder" fromto="0 0 0 0 0.12 0" size="0.04"/>
            <body name="wrist_2_link" pos="0 0.1333 0">
              <joint name="wrist_2" class="size1" axis="0 0 1" range="-6.2832 6.2832"/>
              <inertial pos="0 0 0.0997" mass="1.3" diaginertia="0.0021 0.0021 0.0010"/>
              <geom type="cylinder" fromto="0 0 0 0 0 0.1" size="0.04"/>
              <body name="wrist_3_link" pos="0 0 0.0997">
                <joint name="wrist_3" class="size1" axis="0 1 0" range="-6.2832 6.2832"/>
                <inertial pos="0 0.0771 0" mass="0.365" diaginertia="0.00016 0.00022 0.00016"/>
                <geom name="flange" type="cylinder" fromto="0 0 0 0 0.0996 0" size="0.035"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <!-- the block of a contact scenario: at shoulder_pan = 0 its face touches the forearm's side (the forearm
         turns toward +y as the pan angle grows); encmc turns its body to environment.block_angle about the pan
         axis, and without a block angle it takes no contacts. Stiff (solref's 5-ms time constant, critically
         damped), frictionless and one-dimensional, its contact the pair's (priority 1), as the yaw-pitch model's -->
    <body name="block">
      <geom name="block" type="box" pos="0.62 0.197 0.1625" size="0.12 0.15 0.1" contype="1" conaffinity="1"
            priority="1" condim="1" friction="0 0 0" solref="0.005 1" solimp="0.9 0.95 0.001"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" gear="12.0" ctrllimited="true" ctrlrange="-12.5 12.5"/>
    <motor name="shoulder_lift" joint="shoulder_lift" gear="12.0" ctrllimited="true" ctrlrange="-12.5 12.5"/>
    <motor name="elbow" joint="elbow" gear="12.0" ctrllimited="true" ctrlrange="-12.5 12.5"/>
    <motor name="wrist_1" joint="wrist_1" gear="4.5" ctrllimited="true" ctrlrange="-6.2 6.2"/>
    <motor name="wrist_2" joint="wrist_2" gear="4.5" ctrllimited="true" ctrlrange="-6.2 6.2"/>
    <motor name="wrist_3" joint="wrist_3" gear="4.5" ctrllimited="true" ctrlrange="-6.2 6.2"/>
  </actuator>
</mujoco>
