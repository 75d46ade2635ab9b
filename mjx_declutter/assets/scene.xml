<!-- The world of every scene: solver options, contact defaults, floor, light and scene_cam.
     A template: scene.build_mjcf fills each placeholder from the EnvConfig or from a constant in scene.py,
     then appends table.xml, arm.xml and the object bodies (MuJoCo merges repeated top-level sections). -->
<mujoco model="mjx_declutter_${task}_${preset}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="${timestep}" iterations="${iterations}" ls_iterations="${ls_iterations}"
          integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_geom_pairs" data="${max_geom_pairs}"/>
    <numeric name="max_contact_points" data="${max_contact_points}"/>
  </custom>
  <visual><global offwidth="1280" offheight="960"/></visual>
  <default>
    <joint damping="2" armature="0.05"/>
    <!-- scene.CONTACT_SOL: the push scene keeps MuJoCo's defaults, the decluttering presets stiffer ones -->
    <geom solref="${solref}" solimp="${solimp}"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.8 0.8 0.8"
             width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="${table_xy} 2.5" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="0" conaffinity="0" group="0"/>
    <!-- On the 45 degree line through the table centre, opposite the arm (scene.camera_pos), looking down it. -->
    <camera name="scene_cam" pos="${camera_pos}" xyaxes="0 1 0 -0.70710678 0 0.70710678" fovy="${camera_fovy}"/>
  </worldbody>
</mujoco>
