"""Baselines that posegraph-map is benchmarked against (not used by the pipeline itself).

* ``opencv_handeye``: classical hand-eye calibration (OpenCV ``calibrateHandEye`` with its five
  methods and ``calibrateRobotWorldHandEye`` with its two), targets from the QR codes;
* ``multiway``: Open3D's multiway registration (pose graph of pairwise ICP edges).
"""
