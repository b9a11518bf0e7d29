# A large WRS-style wall: ~32 m^2 of flat panels and concave/convex arcs, six crawler
# stations, 44 codes from 7 mm to 140 mm, about 230 captures (use --scale for more).
name: large
description: 32 m^2 wall of flat, concave and convex sections, 6 stations, 44 codes of 7-140 mm, ~230 captures (benchmarks - --scale 5 for 1000+)
wall:
  height_m: 2.5
  bottom_z_m: -0.5
  sections:
    - {kind: flat, length_m: 3.0}
    - {kind: arc, radius_m: 2.0, angle_deg: 60, bend: concave}
    - {kind: flat, length_m: 3.0}
    - {kind: arc, radius_m: 1.5, angle_deg: 45, bend: convex}
    - {kind: flat, length_m: 3.5}
stations:
  - {u_m: 1.0}
  - {u_m: 3.2}
  - {u_m: 5.4}
  - {u_m: 7.6}
  - {u_m: 9.8}
  - {u_m: 11.8}
random_codes:
  count: 44
  sizes_mm: [7, 10, 15, 20, 30, 50, 80, 100, 140, 7, 25]
  min_gap_m: 0.03
robot:
  wall_distance_m: 0.7
captures:
  far_per_station: 24
  far_standoff_m: [0.6, 0.9]
  near_per_code: 2
