<!-- The Fetch table: a collision plane at the top (contype 1: objects rest on it) over a visual box that
     stops 1 mm below it. A template: scene.build_mjcf fills the placeholders from scene.TABLE_POS,
     TABLE_HALF and TABLE_TOP. -->
<mujoco>
  <asset>
    <material name="table" rgba="0.55 0.42 0.3 1" specular="0.1"/>
  </asset>
  <worldbody>
    <body name="table" pos="${table_xy} 0">
      <geom name="table_top" type="plane" pos="0 0 ${table_top}" size="${table_half} 0.05"
            material="table" contype="1" conaffinity="0" condim="3" group="0"/>
      <geom name="table_body" type="box" pos="0 0 ${table_body_z}" size="${table_half} ${table_body_half_height}"
            material="table" contype="0" conaffinity="0" group="0"/>
    </body>
  </worldbody>
</mujoco>
