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
    <body name="can" pos="0.36 -0.15 0.75">
      <freejoint name="can"/>
      <geom name="can" type="cylinder" size="0.03 0.05" mass="0.15" rgba="0.2 0.35 0.85 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
    <body name="box" pos="0.36 0.15 0.735">
      <freejoint name="box"/>
      <geom name="box" type="box" size="0.025 0.025 0.035" mass="0.12" rgba="0.85 0.2 0.2 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
    <body name="plate" pos="0.47 0.0 0.706">
      <freejoint name="plate"/>
      <geom name="plate" type="cylinder" size="0.08 0.006" mass="0.3" rgba="0.9 0.9 0.88 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
  </worldbody>
</mujoco>
