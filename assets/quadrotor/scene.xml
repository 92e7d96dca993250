<mujoco model="quadrotor scene">
  <!--
    The arena: the planner's unit square Q = [0,1]^2 scaled by 2 m/unit, i.e. the square
    [0,2] x [0,2] m on the floor (world x, y = 2 q), centred at (1, 1). Robots fly at 1 m.
    mjtestbed.world.Arena loads this file without the <include> below, attaches N robots and
    rescales the floor and cameras for other arena sizes.
  -->
  <include file="quadrotor.xml"/>

  <statistic center="1 1 0.7" extent="2.2" meansize="0.05"/>

  <option timestep="0.002" integrator="implicitfast"/>

  <visual>
    <!-- Fig. 12 renders at 1280 x 960; settings kept light for EGL software rendering (Mesa). -->
    <global offwidth="1280" offheight="960" azimuth="120" elevation="-25"/>
    <quality shadowsize="2048" offsamples="4"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <rgba haze="0.15 0.25 0.35 1"/>
    <map znear="0.01" zfar="50"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <!-- 0.25 m checks: eight across the 2 m arena. -->
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.32 0.34 0.36"
             rgb2="0.26 0.28 0.30" markrgb="0.6 0.6 0.6" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="4 4" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="sun" pos="1 1 5" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <!-- Floor: the 2 m arena plus a 1.5 m margin on every side. The margin is for the perspective
         camera: a path at 1 m seen from it lands on the floor up to ~1.4 m beyond the arena's far
         edge, and a path drawn against the sky reads as hanging off the floor. (A plane collides
         everywhere whatever its size; the size is only what is drawn.) -->
    <geom name="floor" type="plane" pos="1 1 0" size="2.5 2.5 0.05" material="groundplane"
          group="0" condim="3"/>
    <!-- Top-down, orthographic: looks along -z; image right = world +x, image up = world +y. fovy is
         the view's height in metres (2.2: the arena and 0.1 m either side); the renderer reframes it
         from the scenario's render.top_margin. Orthographic, so a waypoint at 1 m and the floor point
         under it share one pixel: paths, footprints and points of interest read as one map. -->
    <camera name="top" pos="1 1 3.4" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="2.2"/>
    <!-- Perspective from the -y side, aimed at (1, 1, 0.5). -->
    <camera name="perspective" pos="1 -1.0 3.2" xyaxes="1 0 0 0 0.803 0.595" fovy="50"/>
  </worldbody>
</mujoco>
