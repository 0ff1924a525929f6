<!--
  Right human arm of the paper's mean participant (177 cm, 72 kg), de Leva (1996) male table.
  The GH centre translates on three slides driven by the shoulder-girdle model (Eq. 5, explicit
  force in coexos_id/physics/forces.py); the shoulder is a ball joint whose elevation
  (angle of the humerus from the downward vertical) drives the girdle.  Numbers are derived in README.md; coexos_id.model rewrites the segment values
  for every participant from coexos_id.anthropometry.
-->
<mujoco model="arm">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <option timestep="0.001" integrator="Euler" jacobian="dense" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <default>
    <default class="arm">
      <joint limited="false" armature="0"/>
      <geom contype="0" conaffinity="0" group="2" rgba="0.85 0.7 0.6 1"/>
      <site group="3" size="0.008" rgba="0 0.8 0.2 1"/>
      <default class="girdle"><joint type="slide" damping="200"/></default>
      <default class="shoulder"><joint type="ball" damping="0.5"/></default>
    </default>
  </default>
  <worldbody>
    <body name="thorax" pos="0 0 0" childclass="arm">
      <inertial pos="-0.18 0 -0.2" mass="30" diaginertia="1 1 1"/>
      <geom type="box" size="0.12 0.09 0.25" pos="-0.18 0 -0.2" rgba="0.8 0.8 0.8 0.3"/>
      <body name="scapula">
        <!-- Effective moving mass of the shoulder girdle at the GH (estimate, README.md). -->
        <inertial pos="0 0 0" mass="0.3" diaginertia="1e-4 1e-4 1e-4"/>
        <joint name="gh_x" class="girdle" axis="1 0 0"/>
        <joint name="gh_y" class="girdle" axis="0 1 0"/>
        <joint name="gh_z" class="girdle" axis="0 0 1"/>
        <geom type="sphere" size="0.025"/>
        <body name="humerus">
          <inertial pos="0 0 -0.165306" mass="1.9512" diaginertia="0.0129991 0.0115805 0.0039952"/>
          <!-- A ball joint: a plane/elevation/rotation sequence would lock at the hanging pose. -->
          <joint name="shoulder" class="shoulder"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.286392" size="0.045"/>
          <site name="ua_strap" pos="0 0 -0.15"/>
          <body name="forearm" pos="0 0 -0.286392">
            <inertial pos="0 0 -0.125044" mass="1.1664" diaginertia="0.00664043 0.00612167 0.00127629"/>
            <joint name="elbow" type="hinge" axis="0 -1 0" damping="0.3"/>
            <joint name="pronation" type="hinge" axis="0 0 -1" damping="0.1"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.273379" size="0.035"/>
            <site name="fa_strap" pos="0 0 -0.164027"/>
            <body name="hand" pos="0 0 -0.273379">
              <inertial pos="0 0 -0.0692323" mass="0.4392" diaginertia="0.00133029 0.000887688 0.000542394"/>
              <geom type="box" size="0.04 0.015 0.045" pos="0 0 -0.05"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
