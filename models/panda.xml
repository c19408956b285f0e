<!-- Franka Emika Panda, 7 joints, without the hand (docs/manipulator.md, "The Panda").
     Kinematic and inertial parameters: the published ones, as MuJoCo Menagerie's
     franka_emika_panda/panda_nohand.xml gives them (link frames, masses, centres of mass,
     full inertia tensors, joint ranges, armature 0.1 kg m^2 and damping 1 N m s/rad per
     joint, position-servo gains, torque limits 87 N m on joints 1-4 and 12 N m on 5-7). Its
     meshes are not used: simple capsules (massless, no collisions) draw the links, and every
     body has an explicit <inertial> (Pinocchio ignores mass inferred from geoms).
     The actuators are as users have them: position servos, <general> with an affine bias
     (kp = gainprm, kv = -biasprm[2]) and a forcerange; plant.actuation = "torque" turns them
     into torque motors with the forcerange as their limits.
     Decision (joint zeros): q = 0 is Franka's "ready" pose [0, -pi/4, 0, -3pi/4, 0, pi/2, 0]
     (joint 7 left at Franka's zero): the frames of link2, link4 and link6 are turned about
     their joint axes by those angles (quat = Menagerie's quat x Rz(-pi/4), x Rz(-3pi/4),
     x Rz(pi/2)) and the three ranges shifted by them. Every joint range then contains 0,
     where the testbed's boxes must have the origin (joint 4's range, [-3.0718, -0.0698] in
     Franka's angles, does not), and the box the design samples is centred on a
     well-conditioned pose (at Franka's zero, joints 1 and 3 are coaxial and M(q)^-1 has
     twice the entries). The kinematics are the same: add -pi/4, -3pi/4 and pi/2 to joints
     2, 4 and 6 to get Franka's angles. Site "tip" at the flange (0.107 m along link 7's
     axis) carries a payload (plant.payload_mass). Physics step 1 ms, Euler integrator
     (Menagerie uses "implicit": with Euler the modelled damping is integrated as the
     nominal model has it, qddot = v exactly behind the inverse dynamics). The camera "video"
     frames the run's video from the side. -->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="960" offheight="720"/>
  </visual>
  <default>
    <default class="panda">
      <geom type="capsule" contype="0" conaffinity="0" mass="0" rgba="0.92 0.93 0.93 1"/>
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <general dyntype="none" biastype="affine" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
      <site size="0.02" rgba="0.9 0.1 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 -2 2.5" dir="0 1 -1"/>
    <camera name="video" pos="0.15 -1.8 0.5" xyaxes="1 0 0 0 0 1"/>
    <body name="link0" childclass="panda">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <geom fromto="0 0 0 0 0 0.24" size="0.06" rgba="0.25 0.25 0.25 1"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1"/>
        <geom fromto="0 0 -0.12 0 0 0.05" size="0.06"/>
        <body name="link2" quat="0.6532814824381883 -0.6532814824381883 -0.2705980500730985 -0.2705980500730985">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <joint name="joint2" range="-0.9774 2.5482"/>
          <geom fromto="0 0 0 0 -0.22 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2"
                      fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <joint name="joint3"/>
            <geom fromto="0 0 -0.1 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0"
                  quat="0.2705980500730985 0.2705980500730985 0.6532814824381883 -0.6532814824381883">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2"
                        fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <joint name="joint4" range="-0.7156 2.2864"/>
              <geom fromto="0 0 0 -0.0825 0.384 0" size="0.055" rgba="0.25 0.25 0.25 1"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2"
                          fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                <joint name="joint5"/>
                <geom fromto="0 0 -0.22 0 0 0" size="0.05"/>
                <body name="link6" quat="0.5 0.5 -0.5 0.5">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2"
                            fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                  <joint name="joint6" range="-1.5883 2.1817"/>
                  <geom fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2"
                              fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                    <joint name="joint7"/>
                    <geom fromto="0 0 -0.02 0 0 0.1" size="0.04" rgba="0.25 0.25 0.25 1"/>
                    <site name="tip" pos="0 0 0.107"/>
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
    <general class="panda" name="actuator1" joint="joint1" gainprm="4500" biasprm="0 -4500 -450"/>
    <general class="panda" name="actuator2" joint="joint2" gainprm="4500" biasprm="0 -4500 -450"
             ctrlrange="-0.9774 2.5482"/>
    <general class="panda" name="actuator3" joint="joint3" gainprm="3500" biasprm="0 -3500 -350"/>
    <general class="panda" name="actuator4" joint="joint4" gainprm="3500" biasprm="0 -3500 -350"
             ctrlrange="-0.7156 2.2864"/>
    <general class="panda" name="actuator5" joint="joint5" gainprm="2000" biasprm="0 -2000 -200"
             forcerange="-12 12"/>
    <general class="panda" name="actuator6" joint="joint6" gainprm="2000" biasprm="0 -2000 -200"
             forcerange="-12 12" ctrlrange="-1.5883 2.1817"/>
    <general class="panda" name="actuator7" joint="joint7" gainprm="2000" biasprm="0 -2000 -200"
             forcerange="-12 12"/>
  </actuator>
</mujoco>
