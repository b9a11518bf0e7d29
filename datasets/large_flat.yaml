# `large` on an all-flat wall of the same length: adjacent far sweeps overlap, but no junction
# and no shared code fixes the slide along the wall between stations (the scan-plan advice case).
name: large_flat
description: large on an all-flat 12.77 m wall with overlapping sweeps but no shared codes - nothing but codes and texture fix the slide along the wall
wall:
  height_m: 2.5
  bottom_z_m: -0.5
  sections:
    - {kind: flat, length_m: 12.77}
stations:
  - {u_m: 0.9}
  - {u_m: 2.5}
  - {u_m: 4.1}
  - {u_m: 5.7}
  - {u_m: 7.3}
  - {u_m: 8.8}
  - {u_m: 10.2}
  - {u_m: 11.7}
random_codes:
  count: 30
  sizes_mm: [7, 10, 15, 20, 30, 50, 80, 100, 140, 7, 25]
  min_gap_m: 0.03
  shared_per_pair: 0
  shared_sizes_mm: [30, 50, 20, 40]
  shared_band_m: 0.2
robot:
  wall_distance_m: 0.6
captures:
  far_per_station: 14
  far_standoff_m: [0.6, 0.9]
  far_overlap_m: 0.25
  near_per_code: 2
