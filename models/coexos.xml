<!--
  Co-Exos: 11-DOF upper-limb rehabilitation exoskeleton (Zhang et al. 2018), right-arm build.
  5 active revolute joints R1-R5, sliders P1-P4, passive rotations R_ua / R_fa at the cuffs.
  World frame: origin at the participant's GH centre at phi = 0 (arm hanging), x lateral,
  y anterior, z up.  Every number is derived in README.md; SI units; angles in radians.
  Joint ranges are stored for reference; limits are NOT enforced by MuJoCo (limited="false"):
  end stops are explicit smooth forces in coexos_id/physics/forces.py, so the step has no constraint solver.
-->
<mujoco model="coexos">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <option timestep="0.001" integrator="Euler" jacobian="dense" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <default>
    <default class="coexos">
      <joint limited="false" damping="0" armature="0"/>
      <geom contype="0" conaffinity="0" group="1" rgba="0.55 0.6 0.68 1"/>
      <site group="3" size="0.008" rgba="1 0.4 0 1"/>
      <default class="active"><joint type="hinge"/></default>
      <default class="slider"><joint type="slide"/></default>
      <default class="cuff_rotation"><joint type="hinge" armature="1e-4"/></default>
    </default>
  </default>
  <worldbody>
    <!-- Base plate of P1 hangs from the cantilever d0 = 30 mm above the GH (Table 4). -->
    <body name="p1_carriage" pos="0 0 0.03" childclass="coexos">
      <inertial pos="0 0 0.08" mass="1.5" diaginertia="0.008 0.008 0.012"/>
      <joint name="P1" class="slider" damping="30" axis="1 0 0" range="-0.05 0.05"/>
      <geom type="box" size="0.09 0.03 0.008" pos="0 0 0.10"/>
      <body name="p2_carriage">
        <inertial pos="0 0 0.06" mass="1.5" diaginertia="0.008 0.008 0.012"/>
        <joint name="P2" class="slider" damping="30" axis="0 1 0" range="-0.05 0.05"/>
        <geom type="box" size="0.03 0.09 0.008" pos="0 0 0.08"/>
        <body name="r1_link">
          <!-- R1: plane of elevation, vertical axis through the GH centre. -->
          <inertial pos="0 0 0.04" mass="3.0" diaginertia="0.02 0.02 0.01"/>
          <joint name="R1" class="active" damping="2" armature="0.64" axis="0 0 1" range="-0.5236 2.3562"/>
          <geom type="cylinder" size="0.035 0.04" pos="0 0 0.04"/>
          <body name="r2_link">
            <!-- R2: elevation, axis normal to the elevation plane through the exo shoulder centre o2. -->
            <inertial pos="0 0 -0.03" mass="2.0" diaginertia="0.01 0.01 0.005"/>
            <joint name="R2" class="active" damping="3" armature="1.44" axis="0 -1 0" range="0 2.618"/>
            <geom type="cylinder" size="0.04" fromto="0 -0.03 0 0 0.03 0"/>
            <body name="r3_link">
              <!-- R3: in/external rotation about the upper-arm axis (semicircular guide). -->
              <inertial pos="0 0 -0.16" mass="2.5" diaginertia="0.03 0.03 0.008"/>
              <joint name="R3" class="active" damping="1" armature="0.576" axis="0 0 -1" range="-1.5708 1.5708"/>
              <geom type="capsule" fromto="0 0.07 -0.02 0 0.07 -0.30" size="0.012"/>
              <body name="p3_carriage" pos="0 0 -0.18">
                <!-- P3 slides along the upper arm towards o2; d3 = 0-120 mm (Table 4). -->
                <inertial pos="0 0 0" mass="0.25" diaginertia="2e-4 2e-4 3e-4"/>
                <joint name="P3" class="slider" damping="15" axis="0 0 1" range="0 0.12"/>
                <geom type="cylinder" size="0.07 0.01" rgba="0.7 0.7 0.75 0.5"/>
                <body name="ua_cuff">
                  <inertial pos="0 0 0" mass="0.15" diaginertia="3e-4 3e-4 4e-4"/>
                  <joint name="R_ua" class="cuff_rotation" axis="0 -1 0" range="-0.5236 0.5236"/>
                  <geom type="cylinder" size="0.058 0.02" rgba="0.2 0.5 0.9 0.5"/>
                  <site name="ua_cuff_exo"/>
                </body>
              </body>
              <body name="r4_link" pos="0 0 -0.316392">
                <!-- R4: elbow, placed at d0 + upper-arm length (adjustable unit, §2.2). -->
                <inertial pos="0 0 -0.10" mass="1.2" diaginertia="0.008 0.008 0.002"/>
                <joint name="R4" class="active" damping="0.8" armature="0.1" axis="0 -1 0" range="0 2.618"/>
                <geom type="capsule" fromto="0 0.06 0 0 0.06 -0.25" size="0.010"/>
                <body name="r5_link">
                  <!-- R5: forearm in/external rotation (semicircular guide). -->
                  <inertial pos="0 0 -0.16" mass="0.6" diaginertia="0.003 0.003 0.002"/>
                  <joint name="R5" class="active" damping="0.5" armature="0.576" axis="0 0 -1" range="-1.5708 1.5708"/>
                  <body name="p4_carriage" pos="0 0 -0.164027">
                    <inertial pos="0 0 0" mass="0.2" diaginertia="1.5e-4 1.5e-4 2.5e-4"/>
                    <joint name="P4" class="slider" damping="15" axis="0 0 1" range="-0.03 0.03"/>
                    <geom type="cylinder" size="0.055 0.01" rgba="0.7 0.7 0.75 0.5"/>
                    <body name="fa_cuff">
                      <inertial pos="0 0 0" mass="0.12" diaginertia="2e-4 2e-4 3e-4"/>
                      <joint name="R_fa" class="cuff_rotation" axis="0 -1 0" range="-0.5236 0.5236"/>
                      <geom type="cylinder" size="0.045 0.02" rgba="0.2 0.5 0.9 0.5"/>
                      <site name="fa_cuff_exo"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
