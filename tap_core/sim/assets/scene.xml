<!-- Tabletop scene for the WidowX 250: table, floor, lights and the third-person camera.
     Task objects, distractors and tablecloths are added per episode with MjSpec (tap_core.sim). -->
<mujoco model="widowx250_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0066667" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <size memory="8M"/>
  <visual>
    <global offwidth="128" offheight="128"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.48 0.33" rgb2="0.5 0.37 0.25"
             mark="random" random="0.08" markrgb="0.55 0.42 0.28" width="128" height="128"/>
    <material name="table_mat" texture="wood" texrepeat="4 4"/>
    <material name="floor_mat" rgba="0.32 0.33 0.36 1"/>
    <material name="tape_mat" rgba="0.1 0.1 0.1 1"/>
  </asset>
  <include file="widowx250.xml"/>
  <worldbody>
    <light name="key" pos="0.3 0 1.2" dir="0 0 -1" directional="true" castshadow="false"
           diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="3 3 3" pos="0 0 -0.75" material="floor_mat"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="0.42 0.55 0.02" pos="0.22 0 -0.02" material="table_mat"
          friction="0.6 0.005 0.0001"/>
    <camera name="third_person" mode="fixed" fovy="42" pos="-0.16 0 0.36"/>
  </worldbody>
</mujoco>
