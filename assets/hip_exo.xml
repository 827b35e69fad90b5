<!--
  SMAT bilateral hip exoskeleton (paper Table III): a pelvis-mounted frame and two thigh links,
  5.94 kg in all, grafted onto myo-sim's myolegs26 by smat_env.build_model() with MjSpec:
    exo_frame    -> parented to `pelvis`  (pelvis frame: x anterior, y superior, z right)
    exo_thigh_r  -> parented to `femur_r` (femur frame: origin at the hip centre, y along the shaft)
    exo_thigh_l  -> parented to `femur_l`
  Mass budget (kg): backpack (Raspberry Pi 4B, battery, CAN) 1.60, two side plates 0.32 each,
  two MyActuator X8-25 housings 0.95 each (frame total 4.14); each thigh link = bar 0.35 + cuff 0.55.
  The actuated flexion/extension axis is not modelled as a joint of the device: the motor torque acts
  coaxially on the human `hip_flexion_r/l` joints (ideal transmission, added in smat_env.build_model).
  Each cuff hangs on a passive, spring-loaded abduction hinge (lateral compliance, paper Sec. II-B).
  No device geom collides with anything (contype = conaffinity = 0).
-->
<mujoco model="smat_hip_exo">
  <default>
    <default class="exo">
      <geom contype="0" conaffinity="0" group="1" rgba="0.15 0.15 0.17 1"/>
      <joint armature="0.005" damping="0.5" stiffness="20" limited="true" range="-0.3 0.3"/>
    </default>
  </default>
  <worldbody>
    <body name="exo_frame" childclass="exo">
      <geom name="exo_backpack" type="box" pos="-0.17 0.03 0" size="0.03 0.07 0.10" mass="1.60"/>
      <geom name="exo_side_plate_r" type="box" pos="-0.10 -0.03 0.175" size="0.08 0.05 0.006" mass="0.32"/>
      <geom name="exo_side_plate_l" type="box" pos="-0.10 -0.03 -0.175" size="0.08 0.05 0.006" mass="0.32"/>
      <geom name="exo_motor_r" type="cylinder" pos="-0.0707 -0.0661 0.20" size="0.048 0.022" mass="0.95"
            rgba="0.6 0.6 0.65 1"/>
      <geom name="exo_motor_l" type="cylinder" pos="-0.0707 -0.0661 -0.20" size="0.048 0.022" mass="0.95"
            rgba="0.6 0.6 0.65 1"/>
    </body>
    <body name="exo_thigh_r" childclass="exo">
      <geom name="exo_thigh_bar_r" type="capsule" fromto="0 -0.03 0.115 0 -0.20 0.11" size="0.012" mass="0.35"/>
      <body name="exo_cuff_r" pos="0 -0.22 0.10">
        <joint name="exo_abduction_r" type="hinge" axis="1 0 0"/>
        <geom name="exo_cuff_r" type="box" size="0.05 0.04 0.008" mass="0.55"/>
      </body>
    </body>
    <body name="exo_thigh_l" childclass="exo">
      <geom name="exo_thigh_bar_l" type="capsule" fromto="0 -0.03 -0.115 0 -0.20 -0.11" size="0.012" mass="0.35"/>
      <body name="exo_cuff_l" pos="0 -0.22 -0.10">
        <joint name="exo_abduction_l" type="hinge" axis="1 0 0"/>
        <geom name="exo_cuff_l" type="box" size="0.05 0.04 0.008" mass="0.55"/>
      </body>
    </body>
  </worldbody>
</mujoco>
