<!-- The wheeled sparse-reward task's robot and pen (zforce/WheeledGoals-v0, common/wheeled.py).

A box car on slide joints x, y, z and a hinge about z, driven by two velocity-controlled
wheels (differential drive), in a 4 x 4 m pen, with a goal marker the environment moves to the
current goal. qpos = [car x, y, z, heading, left wheel, right wheel, marker x, marker y]. -->
<mujoco model="wheeled_goals">
  <compiler angle="radian" autolimits="true"/>
  <!-- Warm starting keeps solver state outside (qpos, qvel); without it a restored
       (qpos, qvel) reproduces the recorded trajectory exactly. implicitfast: the velocity
       actuators are stiff against the light wheels. -->
  <option timestep="0.01" integrator="implicitfast">
    <flag warmstart="disable"/>
  </option>

  <default>
    <geom friction="0.4 0.005 0.0001" density="1000"/>
    <joint damping="0"/>
  </default>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.3 0.3 0.3"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.6 0.6 0.6" rgb2="0.5 0.5 0.5"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2.2 2.2 0.1" material="grid"/>
    <!-- The pen: inner faces at x = +-2 and y = +-2. -->
    <geom name="wall_east" type="box" pos="2.05 0 0.15" size="0.05 2.1 0.15" rgba="0.3 0.3 0.35 1"/>
    <geom name="wall_west" type="box" pos="-2.05 0 0.15" size="0.05 2.1 0.15" rgba="0.3 0.3 0.35 1"/>
    <geom name="wall_north" type="box" pos="0 2.05 0.15" size="2.1 0.05 0.15" rgba="0.3 0.3 0.35 1"/>
    <geom name="wall_south" type="box" pos="0 -2.05 0.15" size="2.1 0.05 0.15" rgba="0.3 0.3 0.35 1"/>

    <!-- The car: its frame starts at the wheel axle's height, so the wheels rest on the floor. -->
    <body name="car" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1" range="-1 0.03"/>
      <joint name="heading" type="hinge" axis="0 0 1"/>
      <geom name="chassis" type="box" size="0.15 0.1 0.045" rgba="0.2 0.4 0.8 1"/>
      <!-- The nose shows the heading in rendered frames; it touches nothing. -->
      <geom name="nose" type="box" pos="0.12 0 0.05" size="0.03 0.06 0.01" rgba="0.95 0.95 0.2 1"
            contype="0" conaffinity="0" mass="0"/>
      <body name="left_wheel" pos="0 0.2 0">
        <joint name="left_wheel" type="hinge" axis="0 1 0"/>
        <geom name="left_wheel" type="cylinder" size="0.1 0.025" euler="1.5707963267948966 0 0"
              rgba="0.1 0.1 0.1 1"/>
      </body>
      <body name="right_wheel" pos="0 -0.2 0">
        <joint name="right_wheel" type="hinge" axis="0 1 0"/>
        <geom name="right_wheel" type="cylinder" size="0.1 0.025" euler="1.5707963267948966 0 0"
              rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>

    <!-- The goal marker: a disc of the reach radius (common/wheeled.py REACH) on two horizontal
         slides, so the goal it marks is part of qpos. It collides with nothing and no force
         acts along its slides; the environment places it. -->
    <body name="goal" pos="0 0 0.002">
      <joint name="goal_x" type="slide" axis="1 0 0"/>
      <joint name="goal_y" type="slide" axis="0 1 0"/>
      <geom name="goal" type="cylinder" size="0.6 0.001" rgba="0.2 0.8 0.3 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left_wheel" joint="left_wheel" kv="0.5" ctrlrange="-20 20"/>
    <velocity name="right_wheel" joint="right_wheel" kv="0.5" ctrlrange="-20 20"/>
  </actuator>
</mujoco>
