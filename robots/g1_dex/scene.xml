<!-- Table and graspable objects in front of the G1 (world frame: +X forward, +Z up). -->
<mujoco model="g1_dex_scene">
  <asset>
    <material name="table_wood" rgba="0.55 0.4 0.28 1"/>
  </asset>
  <worldbody>
    <body name="table" pos="0.45 0 0">
      <geom name="table_top" type="box" size="0.2 0.4 0.02" pos="0 0 0.68" material="table_wood" friction="1 0.01 0.001"/>
      <geom name="table_leg_fl" type="box" size="0.02 0.02 0.33" pos="0.17 0.37 0.33" material="table_wood"/>
      <geom name="table_leg_fr" type="box" size="0.02 0.02 0.33" pos="0.17 -0.37 0.33" material="table_wood"/>
      <geom name="table_leg_bl" type="box" size="0.02 0.02 0.33" pos="-0.17 0.37 0.33" material="table_wood"/>
      <geom name="table_leg_br" type="box" size="0.02 0.02 0.33" pos="-0.17 -0.37 0.33" material="table_wood"/>
    </body>
    <body name="box_red" pos="0.38 0.2 0.725">
      <freejoint name="box_red"/>
      <geom name="box_red" type="box" size="0.025 0.025 0.025" mass="0.1" rgba="0.85 0.2 0.2 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
    <body name="box_green" pos="0.38 -0.2 0.725">
      <freejoint name="box_green"/>
      <geom name="box_green" type="box" size="0.02 0.03 0.025" mass="0.08" rgba="0.2 0.7 0.3 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
    <body name="can_blue" pos="0.42 0.0 0.74">
      <freejoint name="can_blue"/>
      <geom name="can_blue" type="cylinder" size="0.025 0.04" mass="0.15" rgba="0.2 0.35 0.85 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
  </worldbody>
</mujoco>
