<!--
Dynamic-interception scene (TIDAL paper §IV): a Franka Panda on a table, a red cube that moves
on the table, and a cabinet whose drawer starts open on the robot's right (-y).

The Panda kinematic chain (body offsets, joint axes and ranges) follows gymnasium_robotics'
kitchen_franka/franka_assets/chain.xml (Apache-2.0, from github.com/vikashplus/franka). Its mesh
files are NOT copied: the loader (gym_intercept/scene.py) points `meshdir` at the installed
gymnasium_robotics package at run time. The low-poly "collision" meshes are used for drawing,
because the software renderer (llvmpipe) pays for every triangle and a 64 px image cannot show
the difference.

Control: the arm has no actuators; a mocap body welded to the `tcp` site moves the hand (the env
rate-limits the mocap). The two fingers are position-actuated. The arm links do not collide; the
palm and finger pads do.

Collision bits (contype / conaffinity): 1 table, 2 target, 4 drawer, 8 hand, 16 cabinet. The target
and the hand declare affinity to what they touch, so the drawer never rubs the cabinet or table.
-->
<mujoco model="intercept">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <visual>
    <!-- No shadows: on the software (Mesa EGL) renderer a shadow pass made every frame 4x slower
         (2.0 vs 0.48 ms at 32 px), and rendering was 85 % of env.step under lerobot-eval. -->
    <quality offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <global offwidth="96" offheight="96"/>
  </visual>

  <asset>
    <mesh name="link0" file="collision/link0.stl"/>
    <mesh name="link1" file="collision/link1.stl"/>
    <mesh name="link2" file="collision/link2.stl"/>
    <mesh name="link3" file="collision/link3.stl"/>
    <mesh name="link4" file="collision/link4.stl"/>
    <mesh name="link5" file="collision/link5.stl"/>
    <mesh name="link6" file="collision/link6.stl"/>
    <mesh name="link7" file="collision/link7.stl"/>
    <mesh name="hand" file="collision/hand.stl"/>
    <mesh name="finger" file="collision/finger.stl" scale="1.75 1.0 1.75"/>
    <material name="panda" rgba="0.92 0.92 0.9 1"/>
    <material name="panda_dark" rgba="0.25 0.25 0.27 1"/>
    <material name="table" rgba="0.55 0.6 0.55 1"/>
    <material name="wood" rgba="0.62 0.45 0.28 1"/>
    <material name="wood_dark" rgba="0.45 0.3 0.18 1"/>
    <material name="target" rgba="0.9 0.1 0.08 1"/>
  </asset>

  <default>
    <default class="vis">
      <geom contype="0" conaffinity="0" group="1" type="mesh" material="panda" mass="0"/>
    </default>
    <default class="arm">
      <!-- Light damping: the weld drives the arm; gravcomp on the links keeps it from sagging. -->
      <joint axis="0 0 1" damping="4" armature="0.1"/>
    </default>
    <default class="pad">
      <geom type="box" size="0.009 0.004 0.024" pos="0 0.004 0.0645" rgba="0.2 0.2 0.2 1" group="1"
            contype="8" conaffinity="21" friction="1.5 0.01 0.001" condim="4" solref="0.004 1"/>
    </default>
    <default class="furniture">
      <geom type="box" material="wood" contype="16" conaffinity="0"/>
    </default>
    <default class="drawer">
      <geom type="box" material="wood_dark" contype="4" conaffinity="0"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0.5 -0.1 1.6" dir="0 0 -1" directional="true" diffuse="0.55 0.55 0.55" castshadow="false"/>
    <geom name="table" type="box" pos="0.35 0 -0.02" size="0.65 0.7 0.02" material="table"
          contype="1" conaffinity="0" friction="0.4 0.005 0.0001"/>
    <camera name="workspace" pos="0.92 -0.1 0.98" xyaxes="0 1 0 -0.894 0 0.447" fovy="38"/>

    <!-- Panda arm, base at the world origin, facing +x. -->
    <body name="link0" childclass="arm">
      <geom class="vis" mesh="link0"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0 -0.04 -0.05" mass="2.7" diaginertia="0.02 0.02 0.005"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom class="vis" mesh="link1"/>
        <body name="link2" quat="0.707107 -0.707107 0 0" gravcomp="1">
          <inertial pos="0 -0.07 0.04" mass="2.7" diaginertia="0.02 0.02 0.005"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="vis" mesh="link2"/>
          <body name="link3" pos="0 -0.316 0" quat="0.707107 0.707107 0 0" gravcomp="1">
            <inertial pos="0.04 0.02 -0.05" mass="2.0" diaginertia="0.015 0.015 0.004"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom class="vis" mesh="link3"/>
            <body name="link4" pos="0.0825 0 0" quat="0.707107 0.707107 0 0" gravcomp="1">
              <inertial pos="-0.04 0.05 0.02" mass="2.0" diaginertia="0.015 0.015 0.004"/>
              <joint name="joint4" range="-3.0718 -0.4"/>
              <geom class="vis" mesh="link4" material="panda"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.707107 -0.707107 0 0" gravcomp="1">
                <inertial pos="0 0.04 -0.1" mass="3.0" diaginertia="0.03 0.03 0.005"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom class="vis" mesh="link5"/>
                <body name="link6" euler="1.57 0 1.57" gravcomp="1">
                  <inertial pos="0.06 0 0.01" mass="1.3" diaginertia="0.005 0.005 0.003"/>
                  <joint name="joint6" range="-1.6573 2.1127"/>
                  <geom class="vis" mesh="link6"/>
                  <body name="link7" pos="0.088 0 0" euler="1.57 0 0.7854" gravcomp="1">
                    <inertial pos="0 0 0.12" mass="1.0" diaginertia="0.005 0.005 0.003"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom class="vis" mesh="link7" material="panda_dark"/>
                    <geom class="vis" mesh="hand" pos="0 0 0.107" quat="0.92388 0 0 -0.382683"/>
                    <!-- Palm collider, so the hand cannot sink through what it grasps. -->
                    <geom name="palm" type="box" pos="0 0 0.15" quat="0.92388 0 0 -0.382683"
                          size="0.025 0.095 0.02" contype="8" conaffinity="21" rgba="0 0 0 0" group="3"/>
                    <!-- Tool centre point: between the finger pads; z along the fingers, y = closing axis. -->
                    <site name="tcp" pos="0 0 0.2299" quat="0.92388 0 0 -0.382683" size="0.005" rgba="0 1 0 0"/>
                    <body name="finger_left" pos="0 0 0.1654" quat="0.92388 0 0 -0.382683">
                      <inertial pos="0 0.01 0.04" mass="0.09" diaginertia="6e-05 6e-05 1e-05"/>
                      <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04" damping="2" armature="0.05"/>
                      <geom class="vis" mesh="finger" material="panda_dark"/>
                      <geom name="pad_left" class="pad"/>
                    </body>
                    <body name="finger_right" pos="0 0 0.1654" quat="0.92388 0 0 -0.382683">
                      <inertial pos="0 -0.01 0.04" mass="0.09" diaginertia="6e-05 6e-05 1e-05"/>
                      <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04" damping="2" armature="0.05"/>
                      <geom class="vis" mesh="finger" quat="0 0 0 1" material="panda_dark"/>
                      <geom name="pad_right" class="pad" pos="0 -0.004 0.0645"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="hand_target" mocap="true" pos="0.4 0 0.25" quat="0 1 0 0">
      <site name="hand_target" size="0.005" rgba="0 0 1 0"/>
    </body>

    <!-- The target: a 5 cm cube (several pixels wide in the 64 px workspace view). -->
    <body name="target" pos="0.48 0.05 0.025">
      <freejoint name="target"/>
      <geom name="target" type="box" size="0.025 0.025 0.025" mass="0.1" material="target"
            contype="2" conaffinity="29" friction="0.5 0.005 0.0001"/>
    </body>

    <!-- Cabinet on the robot's right; its drawer slides out towards the robot (-x). -->
    <body name="cabinet" pos="0.57 -0.3 0" childclass="furniture">
      <geom name="cabinet_top" pos="0 0 0.125" size="0.14 0.1 0.005"/>
      <geom name="cabinet_left" pos="0 0.095 0.06" size="0.14 0.005 0.06"/>
      <geom name="cabinet_right" pos="0 -0.095 0.06" size="0.14 0.005 0.06"/>
      <geom name="cabinet_back" pos="0.135 0 0.06" size="0.005 0.09 0.06"/>
      <body name="drawer" childclass="drawer">
        <!-- qpos = how far the drawer is pulled out (m). -->
        <joint name="drawer" type="slide" axis="-1 0 0" range="0 0.2" damping="15" armature="0.5"/>
        <geom name="drawer_floor" pos="0 0 0.01" size="0.13 0.085 0.005" contype="4"/>
        <geom name="drawer_left" pos="-0.005 0.08 0.045" size="0.125 0.005 0.03"/>
        <geom name="drawer_right" pos="-0.005 -0.08 0.045" size="0.125 0.005 0.03"/>
        <geom name="drawer_back" pos="0.125 0 0.045" size="0.005 0.075 0.03"/>
        <geom name="drawer_front" pos="-0.137 0 0.06" size="0.007 0.09 0.055"/>
        <geom name="handle_bar" pos="-0.172 0 0.07" size="0.006 0.05 0.008" rgba="0.8 0.8 0.82 1"/>
        <geom name="handle_post_left" pos="-0.157 0.045 0.07" size="0.014 0.005 0.006" rgba="0.8 0.8 0.82 1"/>
        <geom name="handle_post_right" pos="-0.157 -0.045 0.07" size="0.014 0.005 0.006" rgba="0.8 0.8 0.82 1"/>
        <site name="drawer_interior" pos="-0.005 0 0.045" size="0.12 0.075 0.03" type="box" rgba="0 0 0 0"/>
      </body>
    </body>
  </worldbody>

  <keyframe>
    <!-- Hand 25 cm above the table, pointing down, fingers open, drawer pulled out 15 cm. Arm joints
         from letting the weld settle from a standard Panda pose; the cube is placed by the env. -->
    <key name="home"
         qpos="0.005614 -0.373235 -0.005697 -2.624376 -0.002292 0.681145 0.002367 0.04 0.04
               0.48 0.05 0.025 1 0 0 0 0.15"
         ctrl="0.04 0.04" mpos="0.4 0 0.25" mquat="0 1 0 0"/>
  </keyframe>

  <equality>
    <weld name="hand_weld" site1="hand_target" site2="tcp" solref="0.01 1"/>
  </equality>

  <actuator>
    <position name="finger_left" joint="finger_left" kp="300" kv="10" ctrlrange="0 0.04" forcerange="-25 25"/>
    <position name="finger_right" joint="finger_right" kp="300" kv="10" ctrlrange="0 0.04" forcerange="-25 25"/>
  </actuator>
</mujoco>
