# A large WRS-style wall as a careful operator scans it: ~32 m^2 of flat panels and
# concave/convex arcs, eight crawler stations 1.6 m apart whose far sweeps share a band of
# wall with each neighbour (far_overlap_m), and two codes in every shared band that are shot
# near from both stations; about 210 captures (use --scale for more).
# Variants: large_no_overlap (no shared band, no shared codes), large_flat (all-flat wall,
# shared band but no shared codes: only the codes fix the slide along the wall).
name: large
description: 32 m^2 wall of flat, concave and convex sections, 8 stations with overlapping sweeps and shared codes, ~210 captures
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
  shared_per_pair: 2
  shared_sizes_mm: [30, 50, 20, 40]
  shared_band_m: 0.2
  shared_spread_heights: true   # one low, one high: codes far apart fix the roll between stations
  shared_grow_size: true        # a code too small to shoot from both stations is printed bigger
robot:
  wall_distance_m: 0.6
captures:
  far_per_station: 14
  far_standoff_m: [0.6, 0.9]
  far_overlap_m: 0.25
  near_per_code: 2
