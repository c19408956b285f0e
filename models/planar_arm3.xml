<!-- Three-link planar arm in the vertical x-z plane under gravity: the same construction as
     models/planar_arm.xml (hinge axes along -y, q = 0 stretched out horizontally, explicit
     <inertial> on every body, geared joints with the reflected rotor inertia as armature and
     a small damping, both modelled; torque motors with ctrlrange, a "tip" site on the last
     link for the payload, 1 ms Euler step). Links: 0.4 m / 3 kg, 0.35 m / 2 kg,
     0.25 m / 1 kg; armatures 1.0, 0.4 and 0.15 kg m^2; limits 120, 60 and 25 N m. -->
<mujoco model="planar_arm3">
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
             armature="1.0"/>
      <inertial pos="0.2 0 0" mass="3" diaginertia="0.004 0.043 0.043"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.035" rgba="0.2 0.4 0.8 1"/>
      <body name="link2" pos="0.4 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" range="-2.2 2.2" damping="0.1"
               armature="0.4"/>
        <inertial pos="0.175 0 0" mass="2" diaginertia="0.002 0.0214 0.0214"/>
        <geom type="capsule" fromto="0 0 0 0.35 0 0" size="0.03" rgba="0.8 0.5 0.2 1"/>
        <body name="link3" pos="0.35 0 0">
          <joint name="wrist" type="hinge" axis="0 -1 0" range="-2.2 2.2" damping="0.05"
                 armature="0.15"/>
          <inertial pos="0.125 0 0" mass="1" diaginertia="0.001 0.0057 0.0057"/>
          <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" rgba="0.3 0.7 0.3 1"/>
          <site name="tip" pos="0.25 0 0" size="0.02" rgba="0.9 0.1 0.1 1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-120 120"/>
    <motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-60 60"/>
    <motor name="wrist" joint="wrist" gear="1" ctrllimited="true" ctrlrange="-25 25"/>
  </actuator>
</mujoco>
