<mujoco model="quadrotor">
  <!--
    Crazyflie-2.x-class nano quadrotor: one rigid body, four thrust actuators with first-order
    motor lag and yaw reaction torque, body-frame linear drag, an IMU site.
    Every constant is sourced in README.md (beside this file).

    Frames: body x forward, y left, z up; the body origin is the centre of mass and the body
    axes are its principal axes. Rotors (Bitcraze numbering, X configuration, seen from above):
        M4 front-left  (+x +y)  CCW        M1 front-right (+x -y)  CW
        M3 rear-left   (-x +y)  CW         M2 rear-right  (-x -y)  CCW
    A clockwise rotor (seen from above) pushes the body counter-clockwise, so its reaction
    torque is +k * thrust about body z; counter-clockwise rotors give -k * thrust.
  -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="quadrotor">
      <site group="5" size="0.004"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" density="0"/>
        <default class="frame_visual">
          <geom type="box" material="pcb"/>
        </default>
        <default class="arm_visual">
          <geom type="capsule" size="0.0025" material="frame"/>
        </default>
        <default class="motor_visual">
          <geom type="cylinder" size="0.0035 0.008" material="motor"/>
        </default>
        <default class="prop_visual">
          <!-- 45 mm propeller disc (radius 22.5 mm). -->
          <geom type="cylinder" size="0.0225 0.0008" material="prop"/>
        </default>
      </default>
      <default class="collision">
        <!-- One box around the frame and rotor discs: contact with the floor or another robot. -->
        <geom group="3" type="box" density="0" condim="3" friction="0.8 0.02 0.001"/>
      </default>
      <!-- ctrl = commanded thrust (N); act = current thrust (N), filtered with time constant
           dynprm[0] (s); force = act. The gear's 6th entry is the yaw reaction torque per
           newton of thrust (m), signed by the rotor's spin. -->
      <default class="rotor">
        <general group="0" dyntype="filterexact" dynprm="0.03" gaintype="fixed" gainprm="1"
                 biastype="none" ctrlrange="0 0.159166" actearly="false"/>
      </default>
      <!-- Linear drag along one body axis: force = b * (ctrl - v_axis), with v_axis the body's
           velocity along that body axis and ctrl the air (wind) velocity along it, m/s
           (0 in still air). gainprm[0] = b = -biasprm[2], N/(m/s). -->
      <default class="drag">
        <general group="1" dyntype="none" gaintype="fixed" biastype="affine" ctrllimited="false"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="pcb" rgba="0.05 0.25 0.12 1"/>
    <material name="frame" rgba="0.85 0.85 0.85 1"/>
    <material name="motor" rgba="0.15 0.15 0.15 1"/>
    <material name="prop" rgba="0.1 0.1 0.1 0.6"/>
    <material name="led" rgba="0.2 0.6 1 1" emission="1"/>
  </asset>

  <worldbody>
    <body name="quadrotor" pos="0 0 1" childclass="quadrotor">
      <freejoint name="root"/>
      <!-- Foerster 2015: m = 27 g; principal moments (off-diagonal products < 6% dropped). -->
      <inertial pos="0 0 0" mass="0.027" diaginertia="1.657171e-05 1.665560e-05 2.926165e-05"/>

      <geom name="pcb" class="frame_visual" size="0.016 0.016 0.003"/>
      <geom name="battery" class="frame_visual" pos="0 0 -0.007" size="0.012 0.0085 0.004" material="motor"/>
      <geom name="led" class="visual" type="sphere" size="0.003" pos="0.012 0 0.004" material="led"/>
      <geom name="arm1" class="arm_visual" fromto="0 0 0  0.032527 -0.032527 0"/>
      <geom name="arm2" class="arm_visual" fromto="0 0 0 -0.032527 -0.032527 0"/>
      <geom name="arm3" class="arm_visual" fromto="0 0 0 -0.032527  0.032527 0"/>
      <geom name="arm4" class="arm_visual" fromto="0 0 0  0.032527  0.032527 0"/>
      <geom name="motor1" class="motor_visual" pos=" 0.032527 -0.032527 0"/>
      <geom name="motor2" class="motor_visual" pos="-0.032527 -0.032527 0"/>
      <geom name="motor3" class="motor_visual" pos="-0.032527  0.032527 0"/>
      <geom name="motor4" class="motor_visual" pos=" 0.032527  0.032527 0"/>
      <geom name="prop1" class="prop_visual" pos=" 0.032527 -0.032527 0.009"/>
      <geom name="prop2" class="prop_visual" pos="-0.032527 -0.032527 0.009"/>
      <geom name="prop3" class="prop_visual" pos="-0.032527  0.032527 0.009"/>
      <geom name="prop4" class="prop_visual" pos=" 0.032527  0.032527 0.009"/>

      <geom name="hull" class="collision" pos="0 0 -0.001" size="0.056 0.056 0.012"/>

      <!-- Thrust acts in the rotor plane through the motor axis; z = 0 (the CoM height) keeps
           the moment arm purely horizontal, a z offset would not change r x F for F along z. -->
      <site name="rotor1" pos=" 0.032527 -0.032527 0"/>
      <site name="rotor2" pos="-0.032527 -0.032527 0"/>
      <site name="rotor3" pos="-0.032527  0.032527 0"/>
      <site name="rotor4" pos=" 0.032527  0.032527 0"/>
      <site name="imu" pos="0 0 0"/>
    </body>
  </worldbody>

  <actuator>
    <general name="thrust1" class="rotor" site="rotor1" gear="0 0 1 0 0  0.005964552"/>
    <general name="thrust2" class="rotor" site="rotor2" gear="0 0 1 0 0 -0.005964552"/>
    <general name="thrust3" class="rotor" site="rotor3" gear="0 0 1 0 0  0.005964552"/>
    <general name="thrust4" class="rotor" site="rotor4" gear="0 0 1 0 0 -0.005964552"/>
    <general name="drag_x" class="drag" site="imu" gear="1 0 0 0 0 0" gainprm="5.565e-3" biasprm="0 0 -5.565e-3"/>
    <general name="drag_y" class="drag" site="imu" gear="0 1 0 0 0 0" gainprm="5.565e-3" biasprm="0 0 -5.565e-3"/>
    <general name="drag_z" class="drag" site="imu" gear="0 0 1 0 0 0" gainprm="6.252e-3" biasprm="0 0 -6.252e-3"/>
  </actuator>

  <sensor>
    <gyro name="body_gyro" site="imu"/>
    <accelerometer name="body_linacc" site="imu"/>
    <framequat name="body_quat" objtype="site" objname="imu"/>
  </sensor>

  <!-- Hover at 1 m: every rotor commands and already produces m g / 4 = 0.027 * 9.81 / 4 N. -->
  <keyframe>
    <key name="hover" qpos="0 0 1 1 0 0 0"
         ctrl="0.0662175 0.0662175 0.0662175 0.0662175 0 0 0"
         act="0.0662175 0.0662175 0.0662175 0.0662175"/>
  </keyframe>
</mujoco>
