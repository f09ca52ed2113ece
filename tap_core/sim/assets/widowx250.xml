<!-- WidowX 250 6-DOF (Trossen/Interbotix), the project's own MJCF with primitive geoms.
     Body offsets and joint ranges follow the Interbotix/Menagerie kinematics (REFERENCE.md).
     Included by scene.xml; angles are radians (set by the scene's <compiler>). -->
<mujocoinclude>
  <default>
    <default class="wx250">
      <joint armature="0.02" damping="1.5" frictionloss="0.01"/>
      <position kp="120" forcerange="-35 35"/>
      <geom contype="1" conaffinity="1" group="2" rgba="0.15 0.15 0.17 1" friction="1 0.005 0.0001"/>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0.015 0.037" armature="0.2" damping="30"/>
        <position kp="300" ctrlrange="0.008 0.037" forcerange="-20 20"/>
        <geom type="box" size="0.02 0.004 0.012" condim="4" friction="2 0.01 0.001"
              solref="0.005 1" solimp="0.95 0.99 0.001" rgba="0.25 0.25 0.28 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="wx250">
      <geom name="base" type="box" size="0.05 0.05 0.036" pos="0 0 0.036"/>
      <body name="shoulder_link" pos="0 0 0.072" gravcomp="1">
        <joint name="waist" axis="0 0 1" range="-3.14 3.14"/>
        <geom name="shoulder" type="cylinder" size="0.035 0.02" pos="0 0 0.02"/>
        <body name="upper_arm_link" pos="0 0 0.03865" gravcomp="1">
          <joint name="shoulder" axis="0 1 0" range="-1.885 1.99"/>
          <geom name="upper_arm" type="capsule" size="0.022" fromto="0 0 0 0.04975 0 0.25"
                mass="0.3"/>
          <body name="upper_forearm_link" pos="0.04975 0 0.25" gravcomp="1">
            <joint name="elbow" axis="0 1 0" range="-2.147 1.606"/>
            <geom name="upper_forearm" type="capsule" size="0.02" fromto="0 0 0 0.175 0 0"
                  mass="0.2"/>
            <body name="lower_forearm_link" pos="0.175 0 0" gravcomp="1">
              <joint name="forearm_roll" axis="1 0 0" range="-3.14 3.14"/>
              <geom name="lower_forearm" type="capsule" size="0.018" fromto="0 0 0 0.075 0 0"
                    mass="0.1"/>
              <body name="wrist_link" pos="0.075 0 0" gravcomp="1">
                <joint name="wrist_angle" axis="0 1 0" range="-1.745 2.147"/>
                <geom name="wrist" type="capsule" size="0.017" fromto="0 0 0 0.045 0 0"
                      mass="0.08"/>
                <body name="gripper_link" pos="0.065 0 0" gravcomp="1">
                  <joint name="wrist_rotate" axis="1 0 0" range="-3.14 3.14"/>
                  <geom name="gripper_palm" type="box" size="0.022 0.045 0.016" pos="0.04 0 0"
                        mass="0.08" rgba="0.3 0.3 0.33 1"/>
                  <site name="ee" pos="0.096 0 0" size="0.004" rgba="1 0 0 0" group="4"/>
                  <body name="left_finger_link" pos="0.066 0 0" gravcomp="1">
                    <joint name="left_finger" class="finger"/>
                    <geom name="left_pad" class="finger" pos="0.02 -0.009 0" mass="0.02"/>
                  </body>
                  <body name="right_finger_link" pos="0.066 0 0" gravcomp="1">
                    <joint name="right_finger" class="finger" axis="0 -1 0"/>
                    <geom name="right_pad" class="finger" pos="0.02 0.009 0" mass="0.02"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="base_link" body2="shoulder_link"/>
    <exclude body1="shoulder_link" body2="upper_arm_link"/>
    <exclude body1="gripper_link" body2="left_finger_link"/>
    <exclude body1="gripper_link" body2="right_finger_link"/>
    <exclude body1="left_finger_link" body2="right_finger_link"/>
  </contact>

  <actuator>
    <position name="waist" joint="waist" class="wx250" ctrlrange="-3.14 3.14"/>
    <position name="shoulder" joint="shoulder" class="wx250" ctrlrange="-1.885 1.99"/>
    <position name="elbow" joint="elbow" class="wx250" ctrlrange="-2.147 1.606"/>
    <position name="forearm_roll" joint="forearm_roll" class="wx250" ctrlrange="-3.14 3.14"/>
    <position name="wrist_angle" joint="wrist_angle" class="wx250" ctrlrange="-1.745 2.147"/>
    <position name="wrist_rotate" joint="wrist_rotate" class="wx250" ctrlrange="-3.14 3.14"/>
    <position name="left_finger" joint="left_finger" class="finger"/>
    <position name="right_finger" joint="right_finger" class="finger"/>
  </actuator>
</mujocoinclude>
