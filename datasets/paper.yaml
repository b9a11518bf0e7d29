# The seed paper's setting at demo size: a 4 m^2 wall (flat, concave arc, flat), one
# crawler station, 12 QR codes of 15-140 mm, about 26 near and far captures.
# Fields and units: posegraph_map/simulator/config.py (ScenarioConfig).
name: paper
description: 4 m^2 flat-plus-curved wall, one station, 12 codes of 15-140 mm, ~26 near and far captures (the demo default)
wall:
  height_m: 1.6
  bottom_z_m: -0.45          # the crawler carries the arm base 0.45 m above the floor
  sections:
    - {kind: flat, length_m: 1.0}
    - {kind: arc, radius_m: 1.2, angle_deg: 45, bend: concave}
    - {kind: flat, length_m: 0.6}
stations:
  - {u_m: 1.2}
codes:   # u: along the wall from its left end, v: height above the floor (metres)
  - {size_mm: 140, u_m: 0.75, v_m: 1.25}
  - {size_mm: 30,  u_m: 1.05, v_m: 1.25}
  - {size_mm: 100, u_m: 1.35, v_m: 1.22}
  - {size_mm: 20,  u_m: 1.62, v_m: 1.20}
  - {size_mm: 15,  u_m: 0.70, v_m: 0.85}
  - {size_mm: 60,  u_m: 0.95, v_m: 0.88}
  - {size_mm: 25,  u_m: 1.20, v_m: 0.85}
  - {size_mm: 80,  u_m: 1.50, v_m: 0.88}
  - {size_mm: 15,  u_m: 1.76, v_m: 0.82}
  - {size_mm: 40,  u_m: 0.85, v_m: 0.48}
  - {size_mm: 120, u_m: 1.20, v_m: 0.47}
  - {size_mm: 50,  u_m: 1.60, v_m: 0.50}
robot:
  wall_distance_m: 0.7
captures:
  far_per_station: 14
  far_standoff_m: [0.6, 0.9]
  near_per_code: 1
