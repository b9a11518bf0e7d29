# Kinova JACO2 6-DoF curved wrist (j2n6s300): classic DH parameters.
# Source: Kinovarobotics/kinova-ros, kinova_driver/src/kinova_arm_kinematics.cpp
# ("parameters stored in DSP chip"); the same values in RIVeR-Lab/wpi_jaco. See ../shared/FACTS.md.
# Link lengths (m): D1 0.2755, D2 0.41, D3 0.2073, D4 0.0741, D5 0.0741, D6 0.160, e2 0.0098;
# wrist bend 60 deg, aa = 30 deg, k = sin(aa)/sin(2aa) = 0.577350.
# Each joint: T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), theta_i = sign * q_i + offset.
# Swap in your arm's calibrated values by copying this file and naming it in session.yaml
# (arm.model: path/to/file.yaml, relative to the session folder).
format: posegraph-map/arm-dh@1
model: kinova-j2n6s300
joint_units: radians          # q columns in captures.csv are radians (the SDK reports degrees)
joints:
  - {a_m: 0.0,  d_m: 0.2755,    alpha_rad: 1.5707963267948966, theta_sign: -1.0, theta_offset_rad: 0.0, continuous: true}
  - {a_m: 0.41, d_m: 0.0,       alpha_rad: 3.141592653589793,  theta_sign: 1.0,  theta_offset_rad: -1.5707963267948966, limits_rad: [0.8203047484373349, 5.462880558742252]}
  - {a_m: 0.0,  d_m: -0.0098,   alpha_rad: 1.5707963267948966, theta_sign: 1.0,  theta_offset_rad: 1.5707963267948966, limits_rad: [0.33161255787892263, 5.951572749300664]}
  - {a_m: 0.0,  d_m: -0.250082, alpha_rad: 1.0471975511965976, theta_sign: 1.0,  theta_offset_rad: 0.0, continuous: true}
  - {a_m: 0.0,  d_m: -0.085563, alpha_rad: 1.0471975511965976, theta_sign: 1.0,  theta_offset_rad: -3.141592653589793, continuous: true}
  - {a_m: 0.0,  d_m: -0.202782, alpha_rad: 3.141592653589793,  theta_sign: 1.0,  theta_offset_rad: 1.5707963267948966, continuous: true}
# d4 = -(D3 + k D4), d5 = -(k D4 + k D5), d6 = -(k D5 + D6).
# Joint ranges of the angles the controller reports (the q columns, same zero as this DH
# table: MoveIt's Home joints reproduce Kinova's home pose, ../shared/FACTS.md). Source:
# Kinovarobotics/kinova-ros, kinova_description/urdf/j2n6s300.xacro: joints 1, 4, 5 and 6 are
# type "continuous" (any number of turns; the driver reports the accumulated angle, e.g.
# 440.8 deg); joint 2 is revolute from 47 to 313 deg, joint 3 from 19 to 341 deg. Used only to
# tell degrees from radians (posegraph_map/joint_units.py), never to clamp.
# Lumped link masses for the gravity-sag model of the arm self-calibration (joints 2 and 3
# deflect in proportion to their gravity torque). Rough values from Kinova's j2n6s300 URDF
# inertials (kinova-ros, kinova_description): upper arm, forearm, two wrist links, and the
# hand with the camera. Each mass sits `fraction` of the way from DH frame `frame`'s origin
# to the next frame's origin. Only the shape of the torque matters: the fitted compliance
# absorbs an overall mass scale. Remove the list to turn the sag terms off.
lumped_masses:
  - {frame: 1, fraction: 0.5, mass_kg: 0.85}
  - {frame: 3, fraction: 0.5, mass_kg: 0.61}
  - {frame: 4, fraction: 0.5, mass_kg: 0.41}
  - {frame: 5, fraction: 0.5, mass_kg: 0.41}
  - {frame: 6, fraction: 0.0, mass_kg: 1.10}
