<!-- Two-link planar arm used only to check MuJoCo-vs-Pinocchio dynamics parity
     (explicit inertials, off-axis centres of mass, damping, springs). -->
<mujoco model="two_link_arm">
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.3" stiffness="2.0"/>
      <inertial pos="0.25 0 0.02" mass="1.3" diaginertia="0.02 0.03 0.025"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.03" mass="0"/>
      <body name="link2" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <inertial pos="0.2 0.01 0" mass="0.7" diaginertia="0.008 0.012 0.01"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.025" mass="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="1"/>
    <motor joint="elbow" gear="1"/>
  </actuator>
</mujoco>
