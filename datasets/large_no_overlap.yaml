# `large` as a hurried operator scans it: the same wall, stations and codes, but each station's
# far sweep covers only its own share of the wall and no code is shot from two stations.
name: large_no_overlap
description: large without the shared bands - each station sweeps only its own share of the wall, no code is shot from two stations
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
  far_overlap_m: 0.0
  near_per_code: 2
