<!-- HCG's Franka Panda. Kinematics, joint limits and masses follow Franka's published
     parameters (frame offsets d1 0.333, d3 0.316, a4 0.0825, a5 -0.0825, d5 0.384, a7 0.088,
     flange 0.107, hand yaw -pi/4, fingers 0.0584 from the hand, TCP 0.1034). Meshes are
     franka_description's, unpacked from a pinned registry package at set-up into @PANDA@.
     Geom groups: 0 robot visual meshes (RGB pictures only), 2 robot collision geoms (also what
     depth and label renders draw), 1 scene objects and table. -->
<mujoco_panda>
  <asset>
    <mesh name="link0_col" file="@PANDA@/collision/link0.stl"/>
    <mesh name="link1_col" file="@PANDA@/collision/link1.stl"/>
    <mesh name="link2_col" file="@PANDA@/collision/link2.stl"/>
    <mesh name="link3_col" file="@PANDA@/collision/link3.stl"/>
    <mesh name="link4_col" file="@PANDA@/collision/link4.stl"/>
    <mesh name="link5_col" file="@PANDA@/collision/link5.stl"/>
    <mesh name="link6_col" file="@PANDA@/collision/link6.stl"/>
    <mesh name="link7_col" file="@PANDA@/collision/link7.stl"/>
    <mesh name="hand_col" file="@PANDA@/collision/hand.stl"/>
    @VISUAL_ASSETS@
  </asset>
  <default>
    <default class="panda">
      <joint axis="0 0 1" limited="true" damping="2" armature="0.1"/>
      <geom contype="1" conaffinity="1" group="2" type="mesh" rgba="0.55 0.6 0.68 1"/>
      <default class="panda_visual">
        <geom contype="0" conaffinity="0" group="0" type="mesh" mass="0" rgba="0.93 0.93 0.93 1"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" damping="10" armature="0.05"/>
        <geom type="box" friction="1.5 0.02 0.002" condim="4" solref="0.004 1" rgba="0.25 0.25 0.27 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="panda" gravcomp="1">
      <geom mesh="link0_col" mass="2.9"/>
      @VIS_link0@
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom mesh="link1_col" mass="2.7"/>
        @VIS_link1@
        <body name="link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom mesh="link2_col" mass="2.73"/>
          @VIS_link2@
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom mesh="link3_col" mass="2.04"/>
            @VIS_link3@
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom mesh="link4_col" mass="2.08"/>
              @VIS_link4@
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom mesh="link5_col" mass="3.0"/>
                @VIS_link5@
                <body name="link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom mesh="link6_col" mass="1.32"/>
                  @VIS_link6@
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom mesh="link7_col" mass="0.2"/>
                    @VIS_link7@
                    <body name="hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343" gravcomp="1">
                      <geom mesh="hand_col" mass="0.73"/>
                      @VIS_hand@
                      <site name="tcp" pos="0 0 0.1034" size="0.004" group="4"/>
                      <camera name="wrist" pos="@CAM_POS@" quat="@CAM_QUAT@" fovy="90"/>
                      <body name="left_finger" pos="0 0 0.0584" childclass="finger" gravcomp="1">
                        <joint name="finger_left"/>
                        <geom name="left_pad" pos="0 0.0085 0.0440" size="0.0105 0.0085 0.0105" mass="0.015"/>
                        <geom name="left_finger_body" pos="0 0.0190 0.0165" size="0.0105 0.0110 0.0170" mass="0.015"/>
                        @VIS_finger@
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" childclass="finger" gravcomp="1">
                        <joint name="finger_right"/>
                        <geom name="right_pad" pos="0 0.0085 0.0440" size="0.0105 0.0085 0.0105" mass="0.015"/>
                        <geom name="right_finger_body" pos="0 0.0190 0.0165" size="0.0105 0.0110 0.0170" mass="0.015"/>
                        @VIS_finger@
                      </body>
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
  <equality>
    <!-- Coupled fingers: the right finger mirrors the left one. -->
    <joint joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    <position name="act_joint1" joint="joint1" kp="4500" dampratio="1" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint2" joint="joint2" kp="4500" dampratio="1" forcerange="-87 87" ctrlrange="-1.7628 1.7628"/>
    <position name="act_joint3" joint="joint3" kp="3500" dampratio="1" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint4" joint="joint4" kp="3500" dampratio="1" forcerange="-87 87" ctrlrange="-3.0718 -0.0698"/>
    <position name="act_joint5" joint="joint5" kp="2000" dampratio="1" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint6" joint="joint6" kp="2000" dampratio="1" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position name="act_joint7" joint="joint7" kp="2000" dampratio="1" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act_fingers" joint="finger_left" kp="800" dampratio="1" forcerange="-70 70" ctrlrange="0 0.04"/>
  </actuator>
</mujoco_panda>
