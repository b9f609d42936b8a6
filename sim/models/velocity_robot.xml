<!-- densnav built-in "velocity": planar point robot, a near single integrator x' = u.
     Two horizontal slide joints (x, y) driven by stiff velocity servos:
     force = kv (u - qvel), mass 1, kv = 10000  ->  time constant tau = mass / kv = 1e-4 s,
     far below the default control period 0.05 s (qvel settles to u within each hold).
     implicitfast integrates the actuator damping implicitly, so the stiff servo is stable at the
     physics timestep 0.005 s (10 physics steps per control period). No contacts, no gravity. -->
<mujoco model="densnav-velocity-robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <geom name="robot" type="sphere" size="0.03" mass="1" contype="0" conaffinity="0"
            rgba="0.1 0.4 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="ux" joint="x" kv="10000" ctrlrange="-1 1"/>
    <velocity name="uy" joint="y" kv="10000" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
