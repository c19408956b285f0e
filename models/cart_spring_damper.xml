<!-- Cart on a spring and damper, the paper's eq. (31): M = 1 kg, k0 = 0.33 N/m, h0 = 1.1 N s/m,
     force input |u| <= 2 N. Physics step 0.5 ms with MuJoCo's Euler integrator (the paper's
     tau_i). The inertial is explicit because Pinocchio ignores mass inferred from geoms. -->
<mujoco model="cart_spring_damper">
  <option timestep="0.0005" integrator="Euler" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="rail" type="box" size="3.5 0.02 0.01" pos="0 0 -0.06" rgba="0.5 0.5 0.5 1"
          contype="0" conaffinity="0"/>
    <body name="cart" pos="0 0 0">
      <joint name="slide" type="slide" axis="1 0 0" stiffness="0.33" springref="0"
             damping="1.1" frictionloss="0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart_box" type="box" size="0.1 0.06 0.04" rgba="0.2 0.4 0.8 1"
            contype="0" conaffinity="0" mass="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slide" gear="1" ctrllimited="true" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
