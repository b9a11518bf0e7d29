"""Calibration boards of known geometry: chessboard, ChArUco and AprilTag grids.

* ``targets``: the target description (``chessboard:9x6:0.0236``), its corner points in the
  board frame, and its ``session.yaml`` form;
* ``detect``: corners in an image (OpenCV; the one module that calls its board detectors);
* ``graph``: the GTSAM graph that refines the hand-eye transform, the board pose and every
  camera from the corners' reprojections and the arm's poses;
* ``calibrate``: the ``posegraph-map calibrate`` workflow for a session with a target.
"""

from posegraph_map.boards.targets import BoardTarget, parse_target

__all__ = ["BoardTarget", "parse_target"]
