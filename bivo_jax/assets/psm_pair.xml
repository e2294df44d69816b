<!-- Two PSM-like instrument arms over the default pick-and-place table (docs/arms.md).

Each arm is a remote-centre-of-motion mechanism at its port (body psm<i>_port, the RCM):
  yaw       hinge about the world x axis through the port,
  pitch     hinge about the yawed y axis through the port,
  insertion slide along the pitched -z axis (the shaft's axis), qpos = port-to-tip distance.
At zero joints the shaft points straight down. The tip (site psm<i>_tip) is the end of the
shaft, a capsule of 4 mm radius (an 8 mm instrument) running 0.60 m back from the tip, so it
passes through the port at every insertion the joint allows.

Ports: 0.45 m above the table's centre plane and 0.20 m out from the midline, beyond each
arm's home (y = +-0.10, z = 0.20): above the planning volume (z <= 0.40), so every tip the
planner can ask for lies below the port, and every task point (homes, bowl, objects) is at
0.27-0.55 m insertion and within the joint ranges.

The environment: the table's top, a plane at z = 0.015 (the upper face of the table box of docs/model.md §1; the
shafts come from above, and below the top outside the table's footprint lies only the
planning volume's 5 cm margin), and the bowl, a dome of 4 cm radius on the table under the
drop point (its top 2.5 cm below the drop height). A plane and a sphere are MJX's cheap
primitive colliders against a capsule: with boxes for both, a sample costs about 7 times as
much on the CPU (docs/arms.md). Names the arm model reads: psm1_*, psm2_* joints, geoms
psm1_shaft, psm2_shaft and bodies psm1_port, psm2_port; every other geom that collides with a
shaft is environment.

Dynamics, for [arms] actuated = true only (docs/arms.md; the kinematic model ignores them): each
joint is a position servo, a <position> actuator whose target is the IK's joint value. The
hinges carry an armature of 0.1 kg m2 (a geared motor's reflected inertia), which dominates the
links' (0.1 kg at the tip: 0.1 rho^2), so their inertia stays within 0.108-0.130 kg m2 over
the insertions 0.27-0.55 m; the slide moves the insertion body, 0.1 kg. The gains make every
joint a critically damped second-order servo of natural frequency 2 pi 10 Hz at the middle
insertion rho = 0.4 m (hinge inertia J = 0.116 kg m2, slide 0.1 kg): kp = J w^2, kv = 2 J w,
so a joint following a target at constant speed lags it by speed * kv / kp = 2 / w = 32 ms.
-->
<mujoco model="psm_pair">
  <compiler angle="radian"/>
  <option gravity="0 0 0"/>
  <default>
    <geom contype="1" conaffinity="1"/>
    <default class="hinge_servo">
      <position kp="460" kv="14.6"/>
    </default>
    <default class="slide_servo">
      <position kp="395" kv="12.6"/>
    </default>
  </default>
  <worldbody>
    <geom name="table" type="plane" pos="0 0 0.015" size="0.199 0.278 0.01" rgba="0.6 0.5 0.4 1"/>
    <geom name="bowl" type="sphere" pos="-0.10 0 0.015" size="0.04" rgba="0.8 0.8 0.9 1"/>

    <body name="psm1_port" pos="0 0.20 0.45">
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
      <joint name="psm1_yaw" type="hinge" axis="1 0 0" armature="0.1" range="-1.66 1.66"/>
      <body name="psm1_pitch">
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <joint name="psm1_pitch" type="hinge" axis="0 1 0" armature="0.1" range="-1.48 1.48"/>
        <body name="psm1_insertion">
          <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
          <joint name="psm1_insertion" type="slide" axis="0 0 -1" range="0.02 0.60"/>
          <geom name="psm1_shaft" type="capsule" fromto="0 0 0  0 0 0.60" size="0.004" rgba="0.2 0.4 0.9 1"/>
          <site name="psm1_tip" pos="0 0 0" size="0.005"/>
        </body>
      </body>
    </body>

    <body name="psm2_port" pos="0 -0.20 0.45">
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
      <joint name="psm2_yaw" type="hinge" axis="1 0 0" armature="0.1" range="-1.66 1.66"/>
      <body name="psm2_pitch">
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <joint name="psm2_pitch" type="hinge" axis="0 1 0" armature="0.1" range="-1.48 1.48"/>
        <body name="psm2_insertion">
          <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
          <joint name="psm2_insertion" type="slide" axis="0 0 -1" range="0.02 0.60"/>
          <geom name="psm2_shaft" type="capsule" fromto="0 0 0  0 0 0.60" size="0.004" rgba="0.9 0.4 0.2 1"/>
          <site name="psm2_tip" pos="0 0 0" size="0.005"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="psm1_yaw" joint="psm1_yaw" class="hinge_servo"/>
    <position name="psm1_pitch" joint="psm1_pitch" class="hinge_servo"/>
    <position name="psm1_insertion" joint="psm1_insertion" class="slide_servo"/>
    <position name="psm2_yaw" joint="psm2_yaw" class="hinge_servo"/>
    <position name="psm2_pitch" joint="psm2_pitch" class="hinge_servo"/>
    <position name="psm2_insertion" joint="psm2_insertion" class="slide_servo"/>
  </actuator>
</mujoco>
