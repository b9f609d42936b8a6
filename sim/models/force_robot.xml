<!-- densnav built-in "force": planar point mass with viscous damping, a double integrator.
     Two horizontal slide joints (x, y), force actuators (gear 1, ctrlrange [-1, 1] N),
     mass 1 kg, joint damping 1 N s/m:  q'' = u - q'.  State x = (qpos, qvel), 4-D.
     Physics timestep 0.005 s, implicitfast (damping integrated implicitly). No contacts, no gravity. -->
<mujoco model="densnav-force-robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="1" armature="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1" armature="0"/>
      <geom name="robot" type="sphere" size="0.03" mass="1" contype="0" conaffinity="0"
            rgba="0.9 0.4 0.1 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="x" gear="1" ctrlrange="-1 1"/>
    <motor name="fy" joint="y" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
