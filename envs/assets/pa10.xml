<!--
  Mitsubishi PA10-7C, geometry A (data sheet: docs/pa10.md section 9).

  Conventions
  * Zero pose: arm straight up; base frame z up at the mounting surface; flange at z = 1.345 m.
  * Hinge axes z, y, z, y, z, y, z (S1 S2 S3 E1 E2 W1 W2), positive by the right-hand rule; this matches
    the standard DH table of pa10.md section 2.2 with q_DH = q_MuJoCo.
  * Joint ranges are stored (`range`, radians (compiler angle="radian"), data-sheet values with S2 +-91 and W2 +-255) but NOT
    enforced: every joint has limited="false" (no constraint rows, reverse-mode gradients through
    mjx.step stay valid). envs/robots.py reads jnt_range into qpjax.JointLimits.
  * Velocity servos (general actuators): force = (kv + b) ctrl - kv qvel, clipped to forcerange = the sheet's
    torque estimates; b = the joint damping, so the servo feeds its viscous friction forward and tracks
    ctrl [rad/s] without steady-state error (force - b qvel = (kv + b)(ctrl - qvel)).
    Bodies carry gravcomp="1" and joints actuatorgravcomp="true": gravity compensation is delivered by the
    actuators, and the TOTAL joint actuator torque (servo + compensation) is clipped to actuatorfrcrange.
  * Damping: placeholders of pa10.md section 7.5. Armature: reflected motor inertia (section 7.4).
  * Contacts disabled. Integrator Euler (joint damping implicit, servo explicit). The servo gains kv are
    chosen so that h kv / armature < 1 at the physics timestep h = 0.002 s (no overshoot, stable whatever
    the configuration, since M >= diag(armature)): kv = 300, 300, 80, 80, 2.5, 2.5, 2.5 N m s/rad.
    (implicitfast is NOT used: MJX's implicit derivative ignores force clamping, which would slow
    torque-saturated joints by (M + h kv)^-1.) The dynamic plant runs several timesteps per control period.
  * Camera `eye`: eye-in-hand, 4 cm beyond the flange on the tool axis, looking along +z of link7.
    MuJoCo cameras look along their -z with +y up in the image, hence xyaxes="1 0 0 0 -1 0"; the computer-vision
    camera frame (x right, y down, z optical axis) then has the same axes as link7.
    fovy = 2 atan(240 / 800) = 33.398 deg (f = 800 px on a 640 x 480 image).
-->
<mujoco model="pa10_7c">
  <compiler angle="radian" autolimits="false"/>
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" limited="false" actuatorgravcomp="true" actuatorfrclimited="true"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.85 0.85 0.85 1"/>
    <general ctrllimited="false" forcelimited="true"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.01" rgba="0.3 0.3 0.35 1"/>
    <body name="base" pos="0 0 0">
      <inertial pos="0 0 0.075" mass="3.04" diaginertia="0.02 0.02 0.02"/>
      <geom type="cylinder" size="0.1 0.1" pos="0 0 0.1"/>
      <body name="link1" pos="0 0 0.200" gravcomp="1">
        <joint name="S1" axis="0 0 1" range="-3.0892327760 3.0892327760" armature="0.75" damping="10" actuatorfrcrange="-265 265"/>
        <inertial pos="0 0 -0.052" mass="9.78" diaginertia="0.065 0.065 0.065"/>
        <geom fromto="0 0 0 0 0 0.115" size="0.09"/>
        <body name="link2" pos="0 0 0.115" gravcomp="1">
          <joint name="S2" axis="0 1 0" range="-1.5882496193 1.5882496193" armature="0.75" damping="10" actuatorfrcrange="-265 265"/>
          <inertial pos="0 0 0.062" mass="8.41" diaginertia="0.0625 0.0625 0.0151"/>
          <geom fromto="0 0 0 0 0 0.280" size="0.06"/>
          <body name="link3" pos="0 0 0.280" gravcomp="1">
            <joint name="S3" axis="0 0 1" range="-3.0368728985 3.0368728985" armature="0.2125" damping="5" actuatorfrcrange="-100 100"/>
            <inertial pos="0 0 0.077" mass="3.52" diaginertia="0.0117 0.0117 0.0063"/>
            <geom fromto="0 0 0 0 0 0.170" size="0.055"/>
            <body name="link4" pos="0 0 0.170" gravcomp="1">
              <joint name="E1" axis="0 1 0" range="-2.3911010752 2.3911010752" armature="0.2125" damping="5" actuatorfrcrange="-100 100"/>
              <inertial pos="0 0 0.045" mass="4.31" diaginertia="0.0251 0.0251 0.0054"/>
              <geom fromto="0 0 0 0 0 0.250" size="0.05"/>
              <body name="link5" pos="0 0 0.250" gravcomp="1">
                <joint name="E2" axis="0 0 1" range="-4.4505895926 4.4505895926" armature="0.00575" damping="2" actuatorfrcrange="-18 18"/>
                <inertial pos="0 0 0.084" mass="3.45" diaginertia="0.0201 0.0201 0.0043"/>
                <geom fromto="0 0 0 0 0 0.250" size="0.045"/>
                <body name="link6" pos="0 0 0.250" gravcomp="1">
                  <joint name="W1" axis="0 1 0" range="-2.8797932658 2.8797932658" armature="0.00575" damping="2" actuatorfrcrange="-18 18"/>
                  <inertial pos="0 0 -0.0315" mass="1.46" diaginertia="0.0017 0.0017 0.0009"/>
                  <geom fromto="0 0 0 0 0 0.060" size="0.035"/>
                  <body name="link7" pos="0 0 0.080" gravcomp="1">
                    <joint name="W2" axis="0 0 1" range="-4.4505895926 4.4505895926" armature="0.00575" damping="2" actuatorfrcrange="-18 18"/>
                    <inertial pos="0 0 -0.0305" mass="0.24" diaginertia="0.000104 0.000104 0.000192"/>
                    <geom type="cylinder" size="0.04 0.01" pos="0 0 -0.01"/>
                    <site name="flange" pos="0 0 0" size="0.01"/>
                    <camera name="eye" pos="0 0 0.04" xyaxes="1 0 0 0 -1 0" fovy="33.398"/>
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
    <general name="v_S1" joint="S1" gainprm="310" biastype="affine" biasprm="0 0 -300" forcerange="-265 265"/>
    <general name="v_S2" joint="S2" gainprm="310" biastype="affine" biasprm="0 0 -300" forcerange="-265 265"/>
    <general name="v_S3" joint="S3" gainprm="85" biastype="affine" biasprm="0 0 -80" forcerange="-100 100"/>
    <general name="v_E1" joint="E1" gainprm="85" biastype="affine" biasprm="0 0 -80" forcerange="-100 100"/>
    <general name="v_E2" joint="E2" gainprm="4.5" biastype="affine" biasprm="0 0 -2.5" forcerange="-18 18"/>
    <general name="v_W1" joint="W1" gainprm="4.5" biastype="affine" biasprm="0 0 -2.5" forcerange="-18 18"/>
    <general name="v_W2" joint="W2" gainprm="4.5" biastype="affine" biasprm="0 0 -2.5" forcerange="-18 18"/>
  </actuator>
</mujoco>
