<!-- Table and graspable objects in front of the G1 (world frame: +X forward, +Z up). The top
     is at 0.80 m (pelvis height), x 0.20-0.60: the height and distance at which both hands
     reach every corner of the task's layout ranges from home (docs/robots.md, "Working volume").
     Object positions here are only the defaults: each episode lays them out from robot.toml
     [task.layout] and a seed. -->
<mujoco model="g1_dex_scene">
  <asset>
    <material name="table_wood" rgba="0.55 0.4 0.28 1"/>
  </asset>
  <worldbody>
    <body name="table" pos="0.40 0 0">
      <geom name="table_top" type="box" size="0.2 0.4 0.02" pos="0 0 0.78" material="table_wood" friction="1 0.01 0.001"/>
      <geom name="table_leg_fl" type="box" size="0.02 0.02 0.38" pos="0.17 0.37 0.38" material="table_wood"/>
      <geom name="table_leg_fr" type="box" size="0.02 0.02 0.38" pos="0.17 -0.37 0.38" material="table_wood"/>
      <geom name="table_leg_bl" type="box" size="0.02 0.02 0.38" pos="-0.17 0.37 0.38" material="table_wood"/>
      <geom name="table_leg_br" type="box" size="0.02 0.02 0.38" pos="-0.17 -0.37 0.38" material="table_wood"/>
    </body>
    <body name="can" pos="0.28 -0.20 0.85">
      <freejoint name="can"/>
      <geom name="can" type="cylinder" size="0.03 0.05" mass="0.15" rgba="0.2 0.35 0.85 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
    <body name="box" pos="0.28 0.20 0.835">
      <freejoint name="box"/>
      <geom name="box" type="box" size="0.025 0.025 0.035" mass="0.12" rgba="0.85 0.2 0.2 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
    <body name="plate" pos="0.28 -0.06 0.806">
      <freejoint name="plate"/>
      <geom name="plate" type="cylinder" size="0.08 0.006" mass="0.3" rgba="0.9 0.9 0.88 1" friction="1.2 0.01 0.001" condim="4" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
    </body>
  </worldbody>
</mujoco>
