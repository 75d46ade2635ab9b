<!-- The Fetch-style 7-DoF arm on its pedestal, the two-finger gripper, and the mocap body welded to the
     gripper that the env moves. scene.ARM_JOINTS lists the hinge joints below, in this order.
     Geom group 1 is the robot (hidden in perception renders), group 3 debug visuals. Robot colliders
     (forearm, palm, fingers) are contype 2 / conaffinity 0: they touch objects only; every other robot
     geom is visual (0 / 0). A template: scene.build_mjcf fills the placeholders from scene.py's constants
     (BASE_POS, SHOULDER_Z, UPPER_ARM, FOREARM, WRIST_TO_GRIP, FINGER_RANGE, GRIP_DOWN_QUAT) and the task's
     GRIPPER_INIT. -->
<mujoco>
  <asset>
    <material name="robot" rgba="0.85 0.85 0.85 1" specular="0.4" shininess="0.5"/>
  </asset>
  <worldbody>
    <body name="robot_base" pos="${base_xy} 0">
      <geom name="pedestal" type="box" pos="0 0 ${pedestal_half_height}"
            size="0.08 0.08 ${pedestal_half_height}" material="robot" contype="0" conaffinity="0" group="1"/>
      <body name="shoulder_pan_link" pos="0 0 ${shoulder_z}" gravcomp="1">
        <joint name="shoulder_pan" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 -0.03 0 0 0.03" size="0.06" material="robot"
              contype="0" conaffinity="0" group="1"/>
        <body name="shoulder_lift_link" pos="0.05 0 0" gravcomp="1">
          <joint name="shoulder_lift" type="hinge" axis="0 1 0"/>
          <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
          <body name="upperarm_roll_link" gravcomp="1">
            <joint name="upperarm_roll" type="hinge" axis="1 0 0"/>
            <geom type="capsule" fromto="0 0 0 ${upper_arm} 0 0" size="0.045" material="robot"
                  contype="0" conaffinity="0" group="1"/>
            <body name="elbow_flex_link" pos="${upper_arm} 0 0" gravcomp="1">
              <joint name="elbow_flex" type="hinge" axis="0 1 0"/>
              <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
              <body name="forearm_roll_link" gravcomp="1">
                <joint name="forearm_roll" type="hinge" axis="1 0 0"/>
                <geom name="forearm" type="capsule" fromto="0.04 0 0 ${forearm} 0 0" size="0.035"
                      material="robot" contype="2" conaffinity="0" group="1"/>
                <body name="wrist_flex_link" pos="${forearm} 0 0" gravcomp="1">
                  <joint name="wrist_flex" type="hinge" axis="0 1 0"/>
                  <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
                  <body name="wrist_roll_link" gravcomp="1">
                    <joint name="wrist_roll" type="hinge" axis="1 0 0"/>
                    <geom type="capsule" fromto="0 0 0 ${wrist_capsule} 0 0" size="0.03" material="robot"
                          contype="0" conaffinity="0" group="1"/>
                    <!-- The approach axis is body x; the fingertips reach scene.FINGER_HALF_LENGTH past the
                         grip site along it (finger pos -0.005 + half length 0.03). -->
                    <body name="gripper" pos="${wrist_to_grip} 0 0" gravcomp="1">
                      <site name="grip" size="0.005" rgba="1 0 0 1" group="3"/>
                      <geom name="palm" type="box" pos="-0.055 0 0" size="0.02 0.06 0.02"
                            material="robot" contype="2" conaffinity="0" group="1"/>
                      <body name="left_finger" pos="-0.005 0 0" gravcomp="1">
                        <joint name="left_finger" type="slide" axis="0 1 0" range="${finger_range}"
                               damping="5" armature="0.01"/>
                        <geom name="left_finger_geom" type="box" pos="0 0.006 0" size="0.03 0.006 0.012"
                              mass="0.1" material="robot" contype="2" conaffinity="0" group="1"/>
                      </body>
                      <body name="right_finger" pos="-0.005 0 0" gravcomp="1">
                        <joint name="right_finger" type="slide" axis="0 -1 0" range="${finger_range}"
                               damping="5" armature="0.01"/>
                        <geom name="right_finger_geom" type="box" pos="0 -0.006 0" size="0.03 0.006 0.012"
                              mass="0.1" material="robot" contype="2" conaffinity="0" group="1"/>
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
    <body name="mocap" mocap="true" pos="${gripper_init}" quat="${grip_down_quat}">
      <geom type="box" size="0.005 0.005 0.005" rgba="0 0.5 1 0.3" contype="0" conaffinity="0" group="3"/>
    </body>
  </worldbody>
  <equality>
    <weld name="grip_weld" body1="mocap" body2="gripper" relpose="0 0 0 1 0 0 0" solref="0.02 1"/>
  </equality>
  <actuator>
    <position name="left_finger" joint="left_finger" kp="300" ctrlrange="${finger_range}"/>
    <position name="right_finger" joint="right_finger" kp="300" ctrlrange="${finger_range}"/>
  </actuator>
</mujoco>
