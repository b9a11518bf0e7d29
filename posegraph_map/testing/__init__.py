"""Fixtures that the tests and the benchmarks share; the product never imports this package.

One place for the camera models of the synthetic scenes and for ``look_at``:

* ``clouds``: depth images of a plane or a cylinder, view pairs (registration tests, ICP bench);
* ``graph_scene``: seeded back-end inputs without images (graph tests, graph bench);
* ``qr_views``: rendered views of one QR code (QR tests).
"""

from __future__ import annotations

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import make_T

D435_COLOR_1280 = CameraIntrinsics(1280, 720, 918.6, 916.0, 631.4, 356.7)
"""A RealSense D435 colour stream at 1280x720 (the simulator's and the paper's camera)."""

D435_640 = CameraIntrinsics(640, 480, 612.4, 610.6, 314.3, 237.8)
"""A RealSense D435 stream at 640x480 (another mode: another field of view, not a scaled 1280)."""


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """T_world_camera of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``.

    The camera's x axis is ``up x z``: with ``up = (0, 0, -1)`` and world z up, image rows run down.
    """
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)
