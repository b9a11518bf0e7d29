# Diagnosis session of multi-station mapping (issue 14): the first three stations of `large`
# (flat, then the concave arc), 640x480, small enough to solve in minutes. Used with
# `python -m benchmarks.station_diagnosis` to compare each station and pair factor with the truth.
name: three_station
description: the first three stations of large (flat and a concave junction) at 640x480, for diagnosing the station links
wall:
  height_m: 2.5
  bottom_z_m: -0.5
  sections:
    - {kind: flat, length_m: 3.0}
    - {kind: arc, radius_m: 2.0, angle_deg: 60, bend: concave}
    - {kind: flat, length_m: 1.5}
stations:
  - {u_m: 0.9}
  - {u_m: 2.5}
  - {u_m: 4.1}
random_codes:
  count: 12
  sizes_mm: [7, 10, 15, 20, 30, 50, 80, 100, 140, 7, 25]
  min_gap_m: 0.03
  shared_per_pair: 2
  shared_sizes_mm: [30, 50, 20, 40]
  shared_band_m: 0.2
robot:
  wall_distance_m: 0.6
captures:
  far_per_station: 14
  far_standoff_m: [0.6, 0.9]
  far_overlap_m: 0.25
  near_per_code: 2
imaging:
  resolution: 640x480
