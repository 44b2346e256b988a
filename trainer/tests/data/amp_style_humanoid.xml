<!-- An AMP-style humanoid written for the tests (not a copy of any public file): 15 bodies,
     nested default classes, childclass, sites, one-hinge knees and elbows, hinge-less hands. -->
<mujoco model="amp-style">
  <default>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <default class="body">
      <geom type="capsule" condim="1" density="1000"/>
      <joint type="hinge" damping="30" stiffness="300" armature="0.02" limited="true"/>
      <site size="0.04" group="3"/>
      <default class="touch">
        <site type="capsule" rgba="0 0 1 0.3"/>
      </default>
    </default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="100 100 0.2"/>
    <body name="pelvis" pos="0 0 1" childclass="body">
      <freejoint name="root"/>
      <geom type="sphere" pos="0 0 0.07" size="0.09"/>
      <body name="torso" pos="0 0 0.24">
        <camera name="back" pos="-3 0 1" xyaxes="0 -1 0 1 0 2" mode="trackcom"/>
        <joint name="abdomen_x" axis="1 0 0" range="-60 60"/>
        <joint name="abdomen_y" axis="0 1 0" range="-60 60"/>
        <joint name="abdomen_z" axis="0 0 1" range="-60 60"/>
        <geom type="sphere" pos="0 0 0.12" size="0.11"/>
        <body name="head" pos="0 0 0.22">
          <joint name="neck_x" axis="1 0 0" range="-60 60"/>
          <joint name="neck_y" axis="0 1 0" range="-60 60"/>
          <joint name="neck_z" axis="0 0 1" range="-60 60"/>
          <geom type="sphere" pos="0 0 0.17" size="0.095"/>
          <site name="head" class="touch" pos="0 0 0.17"/>
        </body>
        <body name="right_upper_arm" pos="0 -0.2 0.24">
          <joint name="right_shoulder_x" axis="1 0 0" range="-60 60"/>
          <joint name="right_shoulder_y" axis="0 1 0" range="-60 60"/>
          <joint name="right_shoulder_z" axis="0 0 1" range="-60 60"/>
          <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
          <site name="right_upper_arm" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
          <body name="right_lower_arm" pos="0 0 -0.27">
            <joint name="right_elbow" axis="0 1 0" range="0 160"/>
            <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
            <site name="right_lower_arm" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
            <body name="right_hand" pos="0 0 -0.26">
              <geom type="sphere" size="0.04"/>
            </body>
          </body>
        </body>
        <body name="left_upper_arm" pos="0 0.2 0.24">
          <joint name="left_shoulder_x" axis="1 0 0" range="-60 60"/>
          <joint name="left_shoulder_y" axis="0 1 0" range="-60 60"/>
          <joint name="left_shoulder_z" axis="0 0 1" range="-60 60"/>
          <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
          <site name="left_upper_arm" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
          <body name="left_lower_arm" pos="0 0 -0.27">
            <joint name="left_elbow" axis="0 1 0" range="0 160"/>
            <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
            <site name="left_lower_arm" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
            <body name="left_hand" pos="0 0 -0.26">
              <geom type="sphere" size="0.04"/>
            </body>
          </body>
        </body>
      </body>
      <body name="right_thigh" pos="0 -0.085 0">
        <joint name="right_hip_x" axis="1 0 0" range="-60 60"/>
        <joint name="right_hip_y" axis="0 1 0" range="-60 60"/>
        <joint name="right_hip_z" axis="0 0 1" range="-60 60"/>
        <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
        <site name="right_thigh" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
        <body name="right_shin" pos="0 0 -0.42">
          <joint name="right_knee" axis="0 1 0" range="0 160"/>
          <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
          <site name="right_shin" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
          <body name="right_foot" pos="0 0 -0.41">
            <joint name="right_ankle_x" axis="1 0 0" range="-60 60"/>
            <joint name="right_ankle_y" axis="0 1 0" range="-60 60"/>
            <joint name="right_ankle_z" axis="0 0 1" range="-60 60"/>
            <geom type="box" pos="0.045 0 -0.02" size="0.09 0.045 0.03"/>
          </body>
        </body>
      </body>
      <body name="left_thigh" pos="0 0.085 0">
        <joint name="left_hip_x" axis="1 0 0" range="-60 60"/>
        <joint name="left_hip_y" axis="0 1 0" range="-60 60"/>
        <joint name="left_hip_z" axis="0 0 1" range="-60 60"/>
        <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
        <site name="left_thigh" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
        <body name="left_shin" pos="0 0 -0.42">
          <joint name="left_knee" axis="0 1 0" range="0 160"/>
          <geom fromto="0 0 0 0 0 -0.3" size="0.05"/>
          <site name="left_shin" class="touch" pos="0 0 -0.15" zaxis="0 0 -1"/>
          <body name="left_foot" pos="0 0 -0.41">
            <joint name="left_ankle_x" axis="1 0 0" range="-60 60"/>
            <joint name="left_ankle_y" axis="0 1 0" range="-60 60"/>
            <joint name="left_ankle_z" axis="0 0 1" range="-60 60"/>
            <geom type="box" pos="0.045 0 -0.02" size="0.09 0.045 0.03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="right_knee" gear="150" joint="right_knee"/>
    <motor gear="200" joint="abdomen_x"/>
  </actuator>
</mujoco>
