<!-- Pedestal, table and graspable objects in front of the Panda (world: +X forward, +Z up). -->
<mujoco model="panda_scene">
  <asset>
    <material name="table_wood" rgba="0.55 0.4 0.28 1"/>
    <material name="pedestal_grey" rgba="0.3 0.3 0.32 1"/>
  </asset>
  <worldbody>
    <body name="pedestal" pos="0 0 0">
      <geom name="pedestal" type="cylinder" size="0.11 0.35" pos="-0.02 0 0.35" material="pedestal_grey"/>
    </body>
    <body name="table" pos="0.6 0 0">
      <geom name="table_top" type="box" size="0.25 0.4 0.02" pos="0 0 0.68" material="table_wood" friction="1 0.01 0.001"/>
      <geom name="table_leg_fl" type="box" size="0.02 0.02 0.33" pos="0.22 0.37 0.33" material="table_wood"/>
      <geom name="table_leg_fr" type="box" size="0.02 0.02 0.33" pos="0.22 -0.37 0.33" material="table_wood"/>
      <geom name="table_leg_bl" type="box" size="0.02 0.02 0.33" pos="-0.22 0.37 0.33" material="table_wood"/>
      <geom name="table_leg_br" type="box" size="0.02 0.02 0.33" pos="-0.22 -0.37 0.33" material="table_wood"/>
    </body>
    <body name="box_red" pos="0.5 0.0 0.725">
      <freejoint name="box_red"/>
      <geom name="box_red" type="box" size="0.02 0.02 0.025" mass="0.08" rgba="0.85 0.2 0.2 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
    <body name="box_green" pos="0.55 0.2 0.725">
      <freejoint name="box_green"/>
      <geom name="box_green" type="box" size="0.02 0.03 0.025" mass="0.08" rgba="0.2 0.7 0.3 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
    <body name="can_blue" pos="0.55 -0.2 0.74">
      <freejoint name="can_blue"/>
      <geom name="can_blue" type="cylinder" size="0.025 0.04" mass="0.15" rgba="0.2 0.35 0.85 1" friction="1.2 0.01 0.001" condim="4"/>
    </body>
  </worldbody>
</mujoco>
