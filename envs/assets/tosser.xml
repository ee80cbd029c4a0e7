<!-- Tosser: a wall-mounted hand (slide + hinge) flicks a capsule towards two baskets.
     Written for torchpref from the parameter table in docs/tasks_mujoco.md (MuJoCo >= 3).
     Units: metres, kilograms, seconds, radians. qpos order: wr_js, wr_jr, ballz, bally, ballx. -->
<mujoco model="tosser">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.002" solver="PGS" iterations="50"/>

  <default>
    <joint limited="true" damping="1" armature="0"/>
    <geom contype="1" conaffinity="1" condim="3" margin="0.001" solref="0.02 1" solimp="0.8 0.8 0.01"
          rgba="0.7 0.7 0.7 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.65 0.65 0.7"
             width="128" height="128"/>
    <material name="floor" texture="grid" texrepeat="6 12"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.85 0.95" rgb2="0.3 0.4 0.55"
             width="64" height="64"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 -1 3" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 -1 0" size="1.5 3 0.125" material="floor"/>

    <body name="wall" pos="0 0 0">
      <geom name="wall" type="capsule" pos="0 0 0.5" size="0.02 0.5" rgba="0.45 0.35 0.3 1"/>
      <body name="hand" pos="0 0 0">
        <joint name="wr_js" type="slide" pos="0 0 0.7" axis="0 0 1" range="-0.6 0.25" damping="10"/>
        <joint name="wr_jr" type="hinge" pos="0 0 0.7" axis="1 0 0" range="-1.57 0.8"/>
        <geom name="palm" type="capsule" size="0.02" fromto="0 0 0.7 0 -0.1 0.6" rgba="0.9 0.7 0.5 1"/>
        <geom name="finger" type="capsule" size="0.02" fromto="0 -0.1 0.6 0 -0.15 0.6"
              rgba="0.9 0.7 0.5 1"/>
      </body>
    </body>

    <body name="object" pos="0 -0.08 1">
      <joint name="ballz" type="slide" axis="0 0 1" limited="false" damping="0.01"/>
      <joint name="bally" type="slide" axis="0 1 0" limited="false" damping="0.01"/>
      <joint name="ballx" type="hinge" axis="1 0 0" limited="false" damping="0.01"/>
      <geom name="object" type="capsule" size="0.05 0.075" rgba="0.2 0.4 0.9 1"/>
    </body>

    <body name="basket_red" pos="0 -1 0">
      <geom name="red_near" type="capsule" size="0.02 0.1" pos="0 -0.1 0.12" euler="0.2 0 0" condim="1"
            rgba="0.9 0.15 0.15 1"/>
      <geom name="red_far" type="capsule" size="0.02 0.1" pos="0 0.1 0.12" euler="-0.2 0 0" condim="1"
            rgba="0.9 0.15 0.15 1"/>
      <geom name="red_bottom" type="capsule" size="0.02 0.08" pos="0 0 0.02" euler="1.57 0 0" condim="1"
            rgba="0.9 0.15 0.15 1"/>
    </body>

    <body name="basket_green" pos="0 -1.5 0">
      <geom name="green_near" type="capsule" size="0.02 0.1" pos="0 -0.1 0.12" euler="0.2 0 0"
            condim="1" rgba="0.15 0.75 0.2 1"/>
      <geom name="green_far" type="capsule" size="0.02 0.1" pos="0 0.1 0.12" euler="-0.2 0 0"
            condim="1" rgba="0.15 0.75 0.2 1"/>
      <geom name="green_bottom" type="capsule" size="0.02 0.08" pos="0 0 0.02" euler="1.57 0 0"
            condim="1" rgba="0.15 0.75 0.2 1"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="slide" joint="wr_js" gear="35"/>
    <motor name="hinge" joint="wr_jr" gear="35"/>
  </actuator>
</mujoco>
