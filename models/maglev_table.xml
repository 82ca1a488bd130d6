<mujoco model="maglev_table">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="2e-06"/>

  <worldbody>
    <geom name="rail_left" size="0.5 0.01 0.01" pos="0 -0.0623 0.2712" type="box" contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>
    <geom name="rail_right" size="0.5 0.01 0.01" pos="0 0.0623 0.2712" type="box" contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>
    <geom name="rail_center" size="0.5 0.01 0.01" pos="0 0 0.2712" type="box" contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>
    <geom name="pad_low_left" size="0.5 0.003 0.003" pos="0 -0.0623 0.2448" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <geom name="pad_low_right" size="0.5 0.003 0.003" pos="0 0.0623 0.2448" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <geom name="pad_high_left" size="0.5 0.003 0.003" pos="0 -0.0623 0.2552" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <geom name="pad_high_right" size="0.5 0.003 0.003" pos="0 0.0623 0.2552" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <geom name="pad_side_pos" size="0.5 0.003 0.003" pos="0 0.0052 0.25" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <geom name="pad_side_neg" size="0.5 0.003 0.003" pos="0 -0.0052 0.25" type="box" contype="0" solref="0.0001" rgba="0.8 0.4 0.1 1"/>
    <light name="sun" pos="0 0 1.5"/>
    <body name="table" pos="0 0 0.25" simple="false">
      <inertial pos="0 0 0" mass="11.4985" diaginertia="0.053 0.066 0.066"/>
      <joint name="table_free" type="free"/>
      <geom name="table_box" size="0.101517 0.08315 0.08315" type="box" contype="0" conaffinity="0" rgba="0.2 0.4 0.8 0.6"/>
      <geom name="skid_z1" size="0.002" pos="0.03315 -0.0623 0" conaffinity="0" solref="0.0001"/>
      <geom name="skid_z2" size="0.002" pos="-0.03315 -0.0623 0" conaffinity="0" solref="0.0001"/>
      <geom name="skid_z3" size="0.002" pos="0.03315 0.0623 0" conaffinity="0" solref="0.0001"/>
      <geom name="skid_z4" size="0.002" pos="-0.03315 0.0623 0" conaffinity="0" solref="0.0001"/>
      <geom name="skid_y1" size="0.002" pos="0.03315 0 0" conaffinity="0" solref="0.0001"/>
      <geom name="skid_y2" size="0.002" pos="-0.03315 0 0" conaffinity="0" solref="0.0001"/>
      <site name="magnet_z1" size="0.003" pos="0.03315 -0.0623 0"/>
      <site name="magnet_z2" size="0.003" pos="-0.03315 -0.0623 0"/>
      <site name="magnet_z3" size="0.003" pos="0.03315 0.0623 0"/>
      <site name="magnet_z4" size="0.003" pos="-0.03315 0.0623 0"/>
      <site name="magnet_y1" size="0.003" pos="0.03315 0 0"/>
      <site name="magnet_y2" size="0.003" pos="-0.03315 0 0"/>
      <site name="sensor_z1" size="0.002" pos="0.02 -0.0623 0"/>
      <site name="sensor_z2" size="0.002" pos="-0.02 -0.0623 0"/>
      <site name="sensor_z3" size="0.002" pos="0.02 0.0623 0"/>
      <site name="sensor_z4" size="0.002" pos="-0.02 0.0623 0"/>
      <site name="sensor_y1" size="0.002" pos="0.02 0 0"/>
      <site name="sensor_y2" size="0.002" pos="-0.02 0 0"/>
      <site name="motor" size="0.003"/>
    </body>
  </worldbody>

  <actuator>
    <general name="pair_z1" site="magnet_z1" gear="0 0 1"/>
    <general name="pair_z2" site="magnet_z2" gear="0 0 1"/>
    <general name="pair_z3" site="magnet_z3" gear="0 0 1"/>
    <general name="pair_z4" site="magnet_z4" gear="0 0 1"/>
    <general name="pair_y1" site="magnet_y1" gear="0 1"/>
    <general name="pair_y2" site="magnet_y2" gear="0 1"/>
    <general name="motor_x" site="motor"/>
  </actuator>
</mujoco>
