<!-- Co-Exos worn by the right arm: the exoskeleton and the arm, joined at the cuffs by the
     tissue model (explicit forces between the sites ua_cuff_exo/ua_strap and fa_cuff_exo/fa_strap,
     coexos_id/physics/forces.py).  No equality constraints, no limits, no contacts. -->
<mujoco model="coexos_scene">
  <include file="coexos.xml"/>
  <include file="arm.xml"/>
  <statistic center="0 0.1 -0.15" extent="0.8"/>
  <visual><global azimuth="120" elevation="-15"/></visual>
  <worldbody>
    <light pos="0.5 0.8 1.5" dir="-0.3 -0.5 -1"/>
  </worldbody>
</mujoco>
