# Like 'paper', plus planted faults the pipeline should flag (listed in truth/faults.yaml):
# two codes with the same text at different places, one capture with an all-zero depth
# image, one with a corrupted reported hand pose (5 cm / 5 deg), one motion-blurred image.
name: faults
description: the paper wall with planted faults - a duplicated QR text, an empty depth image, a 5 cm / 5 deg corrupted hand pose, a motion-blurred image
wall:
  height_m: 1.6
  bottom_z_m: -0.45
  sections:
    - {kind: flat, length_m: 1.0}
    - {kind: arc, radius_m: 1.2, angle_deg: 45, bend: concave}
    - {kind: flat, length_m: 0.6}
stations:
  - {u_m: 1.2}
codes:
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
faults:
  duplicate_texts: 1      # the last code repeats the first code's text
  empty_depth: 1
  corrupted_pose: 1
  corrupted_translation_m: 0.05
  corrupted_rotation_deg: 5.0
  motion_blur: 1
  motion_blur_px: 15
