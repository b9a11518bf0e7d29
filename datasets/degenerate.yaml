# Pure translation: every capture keeps the same hand orientation (camera square to the
# flat wall, no roll, no tilt), so motion alone cannot make the hand-eye rotation
# observable, and its translation is unobservable too (FACTS.md: marginal = prior).
name: degenerate
description: flat wall, one station, every capture with the same hand orientation (pure translation) - hand-eye not observable from motion
wall:
  height_m: 1.6
  bottom_z_m: -0.45
  sections:
    - {kind: flat, length_m: 2.4}
stations:
  - {u_m: 1.2}
codes:
  - {size_mm: 100, u_m: 0.75, v_m: 1.2}
  - {size_mm: 30,  u_m: 1.1,  v_m: 1.2}
  - {size_mm: 60,  u_m: 1.5,  v_m: 1.15}
  - {size_mm: 20,  u_m: 0.8,  v_m: 0.8}
  - {size_mm: 40,  u_m: 1.3,  v_m: 1.0}
  - {size_mm: 15,  u_m: 1.6,  v_m: 0.8}
  - {size_mm: 80,  u_m: 0.9,  v_m: 0.45}
  - {size_mm: 25,  u_m: 1.45, v_m: 0.5}
robot:
  wall_distance_m: 0.7
captures:
  far_per_station: 14
  far_standoff_m: [0.6, 0.9]
  near_per_code: 1
  fixed_orientation: true
  tilt_deg: [0.0, 0.0]
  roll_deg: 0.0
