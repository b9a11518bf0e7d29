"""The back-end: factor graph (``graph.refine_graph``, GTSAM) and map fusion (``fusion.fuse``, open3d TSDF).

Import the submodules directly (``from posegraph_map.backend.graph import refine_graph``); this
package imports nothing heavy by itself.
"""
