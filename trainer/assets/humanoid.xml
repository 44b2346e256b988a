<!-- tasktokens default humanoid: SMPL body topology and order (HUMANOID.md), the project's own
     anthropometric numbers (about 1.70 m, 68 kg), T-pose rest, x forward, y left, z up.
     PD gains are the joints' stiffness/damping; angles in degrees. -->
<mujoco model="tasktokens_humanoid">
  <compiler angle="degree"/>
  <option timestep="0.00833333"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" friction="1 0.005 0.0001"/>
    <body name="Pelvis" pos="0 0 0.89">
      <freejoint name="Pelvis"/>
      <geom type="box" pos="-0.01 0 0.0" size="0.09 0.13 0.07" density="1100"/>
      <body name="L_Hip" pos="-0.005 0.09 -0.08">
        <joint name="L_Hip_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <joint name="L_Hip_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <joint name="L_Hip_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <geom type="capsule" fromto="0 0 -0.03 0 0 -0.33" size="0.06" density="1200"/>
        <body name="L_Knee" pos="0 0 -0.37">
          <joint name="L_Knee_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <joint name="L_Knee_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <joint name="L_Knee_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <geom type="capsule" fromto="0 0 -0.03 0 0 -0.32" size="0.05" density="1200"/>
          <body name="L_Ankle" pos="0 0 -0.37">
            <joint name="L_Ankle_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <joint name="L_Ankle_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <joint name="L_Ankle_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <geom type="box" pos="0.045 0 -0.04" size="0.09 0.045 0.03" density="1000"/>
            <body name="L_Toe" pos="0.14 0 -0.045">
              <joint name="L_Toe_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="L_Toe_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="L_Toe_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <geom type="box" pos="0.025 0 0" size="0.03 0.045 0.025" density="1000"/>
            </body>
          </body>
        </body>
      </body>
      <body name="R_Hip" pos="-0.005 -0.09 -0.08">
        <joint name="R_Hip_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <joint name="R_Hip_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <joint name="R_Hip_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
        <geom type="capsule" fromto="0 0 -0.03 0 0 -0.33" size="0.06" density="1200"/>
        <body name="R_Knee" pos="0 0 -0.37">
          <joint name="R_Knee_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <joint name="R_Knee_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <joint name="R_Knee_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
          <geom type="capsule" fromto="0 0 -0.03 0 0 -0.32" size="0.05" density="1200"/>
          <body name="R_Ankle" pos="0 0 -0.37">
            <joint name="R_Ankle_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <joint name="R_Ankle_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <joint name="R_Ankle_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="800" damping="80" armature="0.02"/>
            <geom type="box" pos="0.045 0 -0.04" size="0.09 0.045 0.03" density="1000"/>
            <body name="R_Toe" pos="0.14 0 -0.045">
              <joint name="R_Toe_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="R_Toe_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="R_Toe_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <geom type="box" pos="0.025 0 0" size="0.03 0.045 0.025" density="1000"/>
            </body>
          </body>
        </body>
      </body>
      <body name="Torso" pos="-0.01 0 0.1">
        <joint name="Torso_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
        <joint name="Torso_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
        <joint name="Torso_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
        <geom type="capsule" fromto="0 -0.07 0.04 0 0.07 0.04" size="0.09" density="1100"/>
        <body name="Spine" pos="0 0 0.12">
          <joint name="Spine_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
          <joint name="Spine_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
          <joint name="Spine_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
          <geom type="capsule" fromto="0 -0.07 0.04 0 0.07 0.04" size="0.09" density="1100"/>
          <body name="Chest" pos="0 0 0.12">
            <joint name="Chest_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
            <joint name="Chest_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
            <joint name="Chest_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="1000" damping="100" armature="0.02"/>
            <geom type="capsule" fromto="0 -0.08 0.06 0 0.08 0.06" size="0.11" density="1000"/>
            <body name="Neck" pos="0 0 0.2">
              <joint name="Neck_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="Neck_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="Neck_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.06" size="0.05" density="1000"/>
              <body name="Head" pos="0 0 0.08">
                <joint name="Head_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
                <joint name="Head_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
                <joint name="Head_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
                <geom type="sphere" pos="0.01 0 0.09" size="0.1" density="1000"/>
              </body>
            </body>
            <body name="L_Thorax" pos="0 0.08 0.12">
              <joint name="L_Thorax_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="L_Thorax_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="L_Thorax_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <geom type="capsule" fromto="0 0.04 0 0 0.10 0" size="0.045" density="1000"/>
              <body name="L_Shoulder" pos="0 0.14 0">
                <joint name="L_Shoulder_x" type="hinge" axis="1 0 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <joint name="L_Shoulder_y" type="hinge" axis="0 1 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <joint name="L_Shoulder_z" type="hinge" axis="0 0 1" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <geom type="capsule" fromto="0 0.03 0 0 0.24 0" size="0.045" density="1000"/>
                <body name="L_Elbow" pos="0 0.27 0">
                  <joint name="L_Elbow_x" type="hinge" axis="1 0 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <joint name="L_Elbow_y" type="hinge" axis="0 1 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <joint name="L_Elbow_z" type="hinge" axis="0 0 1" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <geom type="capsule" fromto="0 0.03 0 0 0.22 0" size="0.04" density="1000"/>
                  <body name="L_Wrist" pos="0 0.25 0">
                    <joint name="L_Wrist_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <joint name="L_Wrist_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <joint name="L_Wrist_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <geom type="capsule" fromto="0 0.01 0 0 0.06 0" size="0.035" density="1000"/>
                    <body name="L_Hand" pos="0 0.08 0">
                      <joint name="L_Hand_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <joint name="L_Hand_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <joint name="L_Hand_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <geom type="sphere" pos="0 0.04 0" size="0.04" density="1000"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
            <body name="R_Thorax" pos="0 -0.08 0.12">
              <joint name="R_Thorax_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="R_Thorax_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <joint name="R_Thorax_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="500" damping="50" armature="0.02"/>
              <geom type="capsule" fromto="0 -0.04 0 0 -0.10 0" size="0.045" density="1000"/>
              <body name="R_Shoulder" pos="0 -0.14 0">
                <joint name="R_Shoulder_x" type="hinge" axis="1 0 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <joint name="R_Shoulder_y" type="hinge" axis="0 1 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <joint name="R_Shoulder_z" type="hinge" axis="0 0 1" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                <geom type="capsule" fromto="0 -0.03 0 0 -0.24 0" size="0.045" density="1000"/>
                <body name="R_Elbow" pos="0 -0.27 0">
                  <joint name="R_Elbow_x" type="hinge" axis="1 0 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <joint name="R_Elbow_y" type="hinge" axis="0 1 0" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <joint name="R_Elbow_z" type="hinge" axis="0 0 1" range="-720 720" stiffness="500" damping="50" armature="0.02"/>
                  <geom type="capsule" fromto="0 -0.03 0 0 -0.22 0" size="0.04" density="1000"/>
                  <body name="R_Wrist" pos="0 -0.25 0">
                    <joint name="R_Wrist_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <joint name="R_Wrist_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <joint name="R_Wrist_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                    <geom type="capsule" fromto="0 -0.01 0 0 -0.06 0" size="0.035" density="1000"/>
                    <body name="R_Hand" pos="0 -0.08 0">
                      <joint name="R_Hand_x" type="hinge" axis="1 0 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <joint name="R_Hand_y" type="hinge" axis="0 1 0" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <joint name="R_Hand_z" type="hinge" axis="0 0 1" range="-180 180" stiffness="300" damping="30" armature="0.02"/>
                      <geom type="sphere" pos="0 -0.04 0" size="0.04" density="1000"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
