<!--
  Upper body of a humanoid (after the CB-i simulator of the thesis, §4.3.3, whose model is not
  public), for the reaching tasks of pgpe_rl.envs.humanoid.

  Frame: x forward, y left, z up (metres, kilograms, degrees in this file). Every joint angle is 0
  in the thesis' initial pose, "standing up straight with the arms down".

  Assumptions (documented departures from a real robot; the thesis gives none of these numbers):
  * Proportions of an adult of height H = 1.70 m and mass M = 70 kg, after Winter's
    anthropometric tables (Biomechanics and Motor Control of Human Movement, Table 4.1):
      segment        length                      mass
      upper arm      0.186 H = 0.32 -> 0.30 m   0.028 M = 1.96 kg
      forearm        0.146 H = 0.25 -> 0.25 m   0.016 M = 1.12 kg
      hand (to the palm centre, where the hand site is) 0.08 m     0.006 M = 0.42 kg
      trunk above the waist joint (thorax + upper abdomen)          20 kg
      head and neck                                                 0.081 M = 5.7 kg
    Shoulder joint centres 0.19 m either side of the spine (biacromial breadth 0.259 H = 0.44 m,
    less the acromion), 0.37 m above the waist joint; waist joint 1.03 m above the floor
    (lumbar spine, L3/L4). Lengths are rounded to 1 cm: the hand site is 0.30 + 0.33 = 0.63 m from
    the shoulder with the elbow straight.
  * The pelvis (and the legs, drawn only) are welded to the world: the thesis' simulator is an
    upper-body model, so balance is not part of the task.
  * Contacts are disabled (no self-collision): the reward does not involve contact and the thesis
    does not mention it; joint limits are the only constraints. A hand may therefore pass through
    the torso (the arm's adduction is limited to 15 degrees, which keeps it mostly outside).
  * Joint ranges are human active ranges of motion (AAOS), narrowed where a robot could not follow
    without self-collision:
      shoulder pitch (flexion +, extension -)        -50 .. 170
      shoulder roll  (abduction +, adduction -)      -15 .. 160
      elbow pitch    (flexion +)                       0 .. 145
      waist yaw      (turn left +)                   -45 .. 45
      torso roll     (lean right +)                  -30 .. 30
      torso pitch    (bend forward +)                -20 .. 60
    The joints of a body are applied in the order listed (MuJoCo composes them like a chain of
    bodies with zero offsets): pitch then roll at the shoulder, yaw then roll then pitch at the
    waist. The two shoulder axes meet at the shoulder centre.
  * Actuators are position servos: the control is each joint's target angle (radians, ctrlrange =
    the joint range), torque = kp (target - q) - kv qdot, clamped to forcerange (a motor's peak
    torque, of the order of human peak joint torques). Gains are chosen for a damping ratio near 1
    with the inertia the joint moves (armature included; 0.8 to 1.2 over the reaching poses) and a
    gravity sag of a few degrees with the arm held horizontal (10 N m at the shoulder, 2.7 N m at
    the elbow):
      joint            kp [N m/rad]   kv [N m s/rad]   forcerange [N m]   inertia seen [kg m^2]
      shoulder pitch   200            20               80                 ~0.45 (straight arm)
      shoulder roll    200            20               80                 ~0.45
      elbow pitch      100             6               50                 ~0.09
      waist yaw        400            35              100                 0.5 .. 1
      torso roll      1000           100              200                 3 .. 4 (gravity: about
      torso pitch     1000           100              200                 3 .. 4  -100 N m/rad)
    Each joint also has armature 0.02 kg m^2 (a geared motor's reflected rotor inertia) and no
    passive damping or friction.
  * Integrator implicitfast (the servo damping is integrated implicitly), timestep 5 ms; the
    environment applies a control every 10 timesteps (50 ms). Against a 0.2 ms timestep, the hand
    is off by 0.5 to 2 mm on average (2 cm at most) over a 100-step reach of a smooth linear
    policy, and by 1 to 2 cm on average over random step targets every 50 ms; the error halves
    with the timestep (first order), at twice the cost.

  The target site is placed by the task (pgpe_rl.envs.humanoid.TASKS); it is drawn but has no
  physics and is only used in the reward. The hand site is the right palm centre.
-->
<mujoco model="upper_body">
  <compiler angle="degree" autolimits="true" inertiafromgeom="true"/>

  <option timestep="0.005" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <joint type="hinge" armature="0.02" damping="0" limited="true"/>
    <geom contype="0" conaffinity="0" rgba="0.75 0.75 0.8 1"/>
    <site group="3"/>
    <position ctrllimited="true" forcelimited="true" inheritrange="1"/>
    <default class="shoulder">
      <position kp="200" kv="20" forcerange="-80 80"/>
    </default>
    <default class="elbow">
      <position kp="100" kv="6" forcerange="-50 50"/>
    </default>
    <default class="waist_yaw">
      <position kp="400" kv="35" forcerange="-100 100"/>
    </default>
    <default class="torso">
      <position kp="1000" kv="100" forcerange="-200 200"/>
    </default>
  </default>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.1 0.12 0.15"
             width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.4 0.45" rgb2="0.3 0.35 0.4"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
    <material name="skin" rgba="0.8 0.8 0.85 1"/>
    <material name="joint" rgba="0.35 0.45 0.6 1"/>
    <material name="target" rgba="0.9 0.15 0.1 1"/>
  </asset>

  <worldbody>
    <light pos="1.5 -1.5 3" dir="-0.5 0.5 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <light pos="-1 1 3" dir="0.3 -0.3 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="grid"/>
    <!-- "side": from the right and a little ahead, for the 2-DoF reach (sagittal plane);
         "front": from ahead and to the right, for the waist's turn in the 4- and 9-DoF reaches -->
    <camera name="side" pos="1.0 -2.3 1.6" xyaxes="0.951 0.310 0 -0.057 0.174 0.983"/>
    <camera name="front" pos="2.4 -0.9 1.7" xyaxes="0.379 0.926 0 -0.209 0.085 0.974"/>

    <!-- the target object: position set per task -->
    <site name="target" type="sphere" size="0.04" pos="0.5 -0.19 1.25" material="target" group="0"/>

    <!-- pelvis welded to the world; legs drawn only -->
    <body name="pelvis" pos="0 0 0.95">
      <geom name="pelvis" type="capsule" fromto="0 -0.1 0 0 0.1 0" size="0.11" mass="10"/>
      <geom name="right_leg" type="capsule" fromto="0 -0.1 -0.05 0 -0.1 -0.9" size="0.07" mass="10"/>
      <geom name="left_leg" type="capsule" fromto="0 0.1 -0.05 0 0.1 -0.9" size="0.07" mass="10"/>

      <body name="torso" pos="0 0 0.08">
        <joint name="waist_yaw" axis="0 0 1" range="-45 45"/>
        <joint name="torso_roll" axis="1 0 0" range="-30 30"/>
        <joint name="torso_pitch" axis="0 1 0" range="-20 60"/>
        <geom name="abdomen" type="capsule" fromto="0 -0.06 0.05 0 0.06 0.05" size="0.1" mass="6"/>
        <geom name="chest" type="capsule" fromto="0 -0.08 0.27 0 0.08 0.27" size="0.13" mass="14"/>
        <geom name="shoulders" type="capsule" fromto="0 -0.17 0.37 0 0.17 0.37" size="0.05" mass="0.01"
              material="joint"/>
        <geom name="neck" type="capsule" fromto="0 0 0.4 0 0 0.47" size="0.04" mass="1.2"/>
        <geom name="head" type="sphere" pos="0 0 0.56" size="0.1" mass="4.5"/>

        <body name="right_upper_arm" pos="0 -0.19 0.37">
          <joint name="right_shoulder_pitch" axis="0 -1 0" range="-50 170"/>
          <joint name="right_shoulder_roll" axis="-1 0 0" range="-15 160"/>
          <geom name="right_upper_arm" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.045" mass="1.96"/>
          <body name="right_forearm" pos="0 0 -0.3">
            <joint name="right_elbow_pitch" axis="0 -1 0" range="0 145"/>
            <geom name="right_forearm" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.035" mass="1.12"/>
            <geom name="right_hand" type="ellipsoid" pos="0 0 -0.31" size="0.03 0.045 0.06" mass="0.42"
                  material="joint"/>
            <site name="right_hand" pos="0 0 -0.33" size="0.015"/>
          </body>
        </body>

        <body name="left_upper_arm" pos="0 0.19 0.37">
          <joint name="left_shoulder_pitch" axis="0 -1 0" range="-50 170"/>
          <joint name="left_shoulder_roll" axis="1 0 0" range="-15 160"/>
          <geom name="left_upper_arm" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.045" mass="1.96"/>
          <body name="left_forearm" pos="0 0 -0.3">
            <joint name="left_elbow_pitch" axis="0 -1 0" range="0 145"/>
            <geom name="left_forearm" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.035" mass="1.12"/>
            <geom name="left_hand" type="ellipsoid" pos="0 0 -0.31" size="0.03 0.045 0.06" mass="0.42"
                  material="joint"/>
            <site name="left_hand" pos="0 0 -0.33" size="0.015"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="right_shoulder_pitch" joint="right_shoulder_pitch" class="shoulder"/>
    <position name="right_shoulder_roll" joint="right_shoulder_roll" class="shoulder"/>
    <position name="right_elbow_pitch" joint="right_elbow_pitch" class="elbow"/>
    <position name="left_shoulder_pitch" joint="left_shoulder_pitch" class="shoulder"/>
    <position name="left_shoulder_roll" joint="left_shoulder_roll" class="shoulder"/>
    <position name="left_elbow_pitch" joint="left_elbow_pitch" class="elbow"/>
    <position name="waist_yaw" joint="waist_yaw" class="waist_yaw"/>
    <position name="torso_roll" joint="torso_roll" class="torso"/>
    <position name="torso_pitch" joint="torso_pitch" class="torso"/>
  </actuator>
</mujoco>
