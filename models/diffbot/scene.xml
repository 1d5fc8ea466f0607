<!--
  The paper's test surface: a flat floor marked with a 0.25 m grid, and the robot on it.
-->
<mujoco model="diffbot scene">
  <include file="diffbot.xml"/>

  <!-- The options (timestep, integrator, cone) come with the robot: diffbot.xml. -->

  <!-- The viewer's framing: both experiments stay within about 1.5 m of the origin
       but the Lissajous, which reaches x = -3.75 m. -->
  <statistic center="0 0 0.1" extent="1.5"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-25"/>
  </visual>

  <asset>
    <!-- One texture tile per 0.25 m grid cell: the floor's texrepeat is 4 per metre. -->
    <texture type="2d" name="grid" builtin="checker" mark="edge" rgb1="0.85 0.85 0.8"
             rgb2="0.85 0.85 0.8" markrgb="0.3 0.3 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="4 4" texuniform="true"/>
  </asset>

  <worldbody>
    <!-- One overhead light, like a lab ceiling. -->
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <!-- Friction on the floor is left to the geoms that touch it: the tire and caster
         classes carry priority 1, so their values rule each contact. -->
    <!-- 10 m x 10 m: room for the 4 m by 4 m Lissajous and a robot that strays. -->
    <geom name="floor" type="plane" size="5 5 0.05" material="grid"/>
  </worldbody>
</mujoco>
