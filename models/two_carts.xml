<!-- Two carts coupled by a spring, each with its own motor: a linear multi-input test plant.
     Cart 1 (1 kg) slides on the rail on a spring to the wall (0.5 N/m, damper 0.8 N s/m);
     cart 2 (0.5 kg) slides on cart 1, so its joint measures the displacement between the two
     carts and its spring (1 N/m) and damper (0.3 N s/m) are the coupling. Motor "push" drives
     cart 1 against the rail (|u1| <= 3 N), motor "split" drives cart 2 against cart 1
     (|u2| <= 2 N). State x = [q1, q2, v1, v2]: q1 absolute [m], q2 relative [m]. Physics
     step 0.5 ms with the Euler integrator, as the cart. Inertials are explicit because
     Pinocchio ignores mass inferred from geoms. -->
<mujoco model="two_carts">
  <option timestep="0.0005" integrator="Euler" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="rail" type="box" size="3.5 0.02 0.01" pos="0 0 -0.06" rgba="0.5 0.5 0.5 1"
          contype="0" conaffinity="0"/>
    <body name="cart1" pos="0 0 0">
      <joint name="cart1" type="slide" axis="1 0 0" stiffness="0.5" springref="0"
             damping="0.8" frictionloss="0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart1_box" type="box" size="0.1 0.06 0.04" rgba="0.2 0.4 0.8 1"
            contype="0" conaffinity="0" mass="0"/>
      <body name="cart2" pos="0 0 0.1">
        <joint name="cart2" type="slide" axis="1 0 0" stiffness="1.0" springref="0"
               damping="0.3" frictionloss="0"/>
        <inertial pos="0 0 0" mass="0.5" diaginertia="0.005 0.005 0.005"/>
        <geom name="cart2_box" type="box" size="0.08 0.05 0.04" rgba="0.8 0.4 0.2 1"
              contype="0" conaffinity="0" mass="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="cart1" gear="1" ctrllimited="true" ctrlrange="-3 3"/>
    <motor name="split" joint="cart2" gear="1" ctrllimited="true" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
