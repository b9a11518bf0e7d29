# Intel RealSense D435 colour camera: typical factory intrinsics, zero distortion
# (../shared/FACTS.md). OpenCV pixel-centre convention. Depth is registered to colour.
# depth_scale: metres per depth unit (D435 default 1 mm).
presets:
  640x480:   {width: 640,  height: 480,  fx: 612.4,  fy: 610.6,  cx: 314.3, cy: 237.8, distortion: [0, 0, 0, 0, 0], depth_scale: 0.001}
  1280x720:  {width: 1280, height: 720,  fx: 918.6,  fy: 916.0,  cx: 631.4, cy: 356.7, distortion: [0, 0, 0, 0, 0], depth_scale: 0.001}
  # 1920x1080: FACTS.md gives fx about 1380; this is the 1280x720 camera scaled by 1.5
  # on the pixel-centre convention.
  1920x1080: {width: 1920, height: 1080, fx: 1377.9, fy: 1374.0, cx: 947.35, cy: 535.3, distortion: [0, 0, 0, 0, 0], depth_scale: 0.001}
default: 1280x720
