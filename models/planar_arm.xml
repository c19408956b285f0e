<!-- Two-link planar arm in the vertical x-z plane under gravity: the manipulator of
     Ferrara, Incremona & Magni 2013 (docs/manipulator.md). Hinge axes along -y, so a positive
     joint angle lifts the link; q = 0 is the arm stretched out horizontally, where gravity
     loads the shoulder most. Link 1: 0.5 m, 2 kg; link 2: 0.4 m, 1 kg; explicit <inertial>
     on every body (Pinocchio ignores mass inferred from geoms). Each joint is driven through
     a gearbox: the motor's reflected rotor inertia is the joint's armature (0.8 and
     0.3 kg m^2), plus a small joint damping (0.1 N m s/rad); the nominal model (Pinocchio)
     knows both. Torque motors with ctrlrange: shoulder +-80 N m, elbow +-40 N m. The site
     "tip" on link 2 is where a payload (plant.payload_mass) is attached, in the plant only.
     Physics step 1 ms, Euler integrator; geoms do not collide. -->
<mujoco model="planar_arm">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="960" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>
  <worldbody>
    <light pos="0 -2 2" dir="0 1 -1"/>
    <geom name="base" type="cylinder" fromto="0 0 -0.9 0 0 -0.05" size="0.05" rgba="0.4 0.4 0.4 1"/>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 -1 0" range="-1.6 1.6" damping="0.1"
             armature="0.8"/>
      <inertial pos="0.25 0 0" mass="2" diaginertia="0.002 0.0417 0.0417"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.035" rgba="0.2 0.4 0.8 1"/>
      <body name="link2" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" range="-2.2 2.2" damping="0.1"
               armature="0.3"/>
        <inertial pos="0.2 0 0" mass="1" diaginertia="0.001 0.0133 0.0133"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" rgba="0.8 0.5 0.2 1"/>
        <site name="tip" pos="0.4 0 0" size="0.02" rgba="0.9 0.1 0.1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-80 80"/>
    <motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
