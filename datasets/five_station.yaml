# The held-out check of multi-station mapping (issue 14): an independent 5-station session as
# the issue describes it, NOT used to tune anything. A 12 m x 2.5 m wall (3 m flat, 2 m
# concave arc R 2.5 m, 2.5 m flat, 2 m convex arc R 2.5 m, 2.5 m flat), five stations 2.4 m
# apart (two of them on the arcs, so yawed against the world), placed with errors of a few cm
# and 1-2 degrees against session.yaml (sigmas 5 cm / 0.03 rad there); adjacent far sweeps
# share about 1-2 m^2 of wall that contains a flat/curved junction; no shared-band codes (codes
# stay near their own station, so hardly any is legible from two stations); ~206 captures.
name: five_station
description: held-out 12 m wall with two arcs, 5 yawed stations 2.4 m apart, overlaps with a junction and no shared codes, ~206 captures
wall:
  height_m: 2.5
  bottom_z_m: -0.5
  sections:
    - {kind: flat, length_m: 3.0}
    - {kind: arc, radius_m: 2.5, angle_deg: 45.8366, bend: concave}
    - {kind: flat, length_m: 2.5}
    - {kind: arc, radius_m: 2.5, angle_deg: 45.8366, bend: convex}
    - {kind: flat, length_m: 2.5}
stations:
  - {u_m: 1.55}
  - {u_m: 3.95}
  - {u_m: 6.35}
  - {u_m: 8.75}
  - {u_m: 11.15}
random_codes:
  count: 52
  sizes_mm: [7, 10, 15, 20, 30, 50, 80, 100, 140, 25]
  min_gap_m: 0.03
  shared_per_pair: 0
robot:
  wall_distance_m: 0.6
  station_error_translation_m: 0.035
  station_error_rotation_deg: 1.5
  station_sigma_translation_m: 0.05
  station_sigma_rotation_rad: 0.03
captures:
  far_per_station: 20
  far_standoff_m: [0.6, 0.9]
  far_overlap_m: 0.5
  near_per_code: 2
