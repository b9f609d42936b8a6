<!-- densnav built-in "flow": a boat, the planar point robot pushed by a position-dependent current.
     Same hull and actuators as the built-in "velocity" robot: two horizontal slide joints (x, y),
     velocity servos kv = 10000 on the water-relative velocity (mass 1, time constant 1e-4 s).
     The current w(x) is not part of this file: sim.flow applies the force kv w(q) of the water
     on the hull through qfrc_applied, recomputed every physics step at the step's predicted
     midpoint, so the ground velocity settles to u + w(x) (x' = w(x) + u). The field (vortex,
     river, ...) is chosen with the robot name, e.g. "flow:river". No contacts, no gravity. -->
<mujoco model="densnav-flow-robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <geom name="robot" type="sphere" size="0.03" mass="1" contype="0" conaffinity="0"
            rgba="0.1 0.7 0.6 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="ux" joint="x" kv="10000" ctrlrange="-1 1"/>
    <velocity name="uy" joint="y" kv="10000" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
