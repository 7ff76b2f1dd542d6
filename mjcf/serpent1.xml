<!--
  Serpent 1: 3-DOF SCARA of Truc et al., Symmetry 2022, 14, 957 (Section 4, Table 1, eq. 24).

  Geometry (DH Table 1): a1 = 0.25 m, a2 = 0.15 m, a3 = 0.070 m, d1 = d2 = d3 = 0, alpha1 = alpha2 = 0,
  alpha3 = +pi. All three joint axes are vertical (parallel to z0). The base frame O0 sits in the world at
  x = a0 = 0.15 m, z = d0 = 0.3725 m (Figure 1). Gravity 9.807 m/s^2 along -z (Section 4).

  How eq. (24) is read here. The paper's text lost its minus signs. DH frame i sits at the DISTAL joint of
  link i, so each centre of mass r_Ci (given in DH frame i) lies at negative x in that frame:
    link 1: r_C1 = (-85.088, 0, 69.331) mm in frame 1 -> 0.164912 m from joint 1 along the link;
    link 2: r_C2 = (-80.403, 0,  3.111) mm in frame 2 -> 0.069597 m from joint 2;
    link 3: r_C3 = (-8.101,  0, 244.765) mm in frame 3 -> 0.061899 m from joint 3; frame 3 is turned by
            alpha3 = pi about x, so its z points down and the tool shaft's centre of mass hangs 0.244765 m
            below the joint plane.
  The signs of the z offsets and of the I_xz products of inertia are not recoverable from the text; they
  are kept as printed. They do not matter: with vertical joint axes and gravity along them, only the
  masses, the in-plane centres of mass and the inertia about the vertical axis (I_zz) enter the
  joint-space dynamics M(q), C(q, qdot), G(q) = 0 of this robot (tests/test_dynamics.py checks the
  analytic M of eqs. 6-8 against MuJoCo's mj_fullM of this file).
  Inertia tensors are about each body's centre of mass, in axes parallel to DH frame i; for link 3 the
  tensor is rotated by alpha3 = pi about x into the body axes used here (only I_xz changes sign).

  Each MuJoCo body frame sits at its link's PROXIMAL joint (body origin = joint axis), x along the link.
  Sites: "wrist" is the origin of DH frame 2 (joint 3's axis), the end-effector point p of eq. (25),
  which has no a3 term; "tool" is the origin of DH frame 3 (0.070 m beyond joint 3).

  Plant perturbations (masses, centres of mass, inertias, friction) and the fault are applied in code
  (asmc_jax.plants), never by editing this file. Joint friction (Table 2) is applied as a generalized
  force by asmc_jax.friction, so no MuJoCo damping, frictionloss or armature is set here. One motor per
  joint, gear 1 (ctrl is the joint torque in N m), no torque limits. Geoms are for display only: they
  carry no mass and take part in no contact.
-->
<mujoco model="serpent1">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.0001" integrator="Euler" gravity="0 0 -9.807">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.75 0.75 0.8 1"/>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0" frictionloss="0" limited="false"/>
  </default>

  <worldbody>
    <light pos="0.3 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.9 0.9 0.9 1"/>
    <body name="base" pos="0.15 0 0.3725">
      <!-- m0 = 7.645 kg; welded to the world, so it has no effect on the dynamics. -->
      <inertial pos="0 0 -0.18" mass="7.645" diaginertia="0.1 0.1 0.02"/>
      <geom type="cylinder" pos="0 0 -0.18" size="0.06 0.18" rgba="0.3 0.3 0.35 1"/>

      <body name="link1" pos="0 0 0">
        <joint name="joint1"/>
        <inertial pos="0.164912 0 0.069331" mass="3.529"
                  fullinertia="0.057219 0.088702 0.033877 0 0.0202 0"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.035"/>

        <body name="link2" pos="0.25 0 0">
          <joint name="joint2"/>
          <inertial pos="0.069597 0 0.003111" mass="1.397"
                    fullinertia="0.002220 0.006817 0.005433 0 0.000381 0"/>
          <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.03" rgba="0.6 0.65 0.8 1"/>

          <body name="link3" pos="0.15 0 0">
            <joint name="joint3"/>
            <!-- r_C3 and I_3 of eq. (24) turned by alpha3 = pi about x: (x, y, z) -> (x, -y, -z). -->
            <inertial pos="0.061899 0 -0.244765" mass="1.315"
                      fullinertia="0.048294 0.048480 0.000423 0 -0.001831 0"/>
            <geom type="capsule" fromto="0 0 0 0.07 0 0" size="0.02" rgba="0.8 0.5 0.4 1"/>
            <geom type="cylinder" pos="0.07 0 -0.15" size="0.01 0.15" rgba="0.8 0.5 0.4 1"/>
            <site name="wrist" pos="0 0 0" size="0.01"/>
            <site name="tool" pos="0.07 0 0" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor1" joint="joint1" gear="1"/>
    <motor name="motor2" joint="joint2" gear="1"/>
    <motor name="motor3" joint="joint3" gear="1"/>
  </actuator>
</mujoco>
