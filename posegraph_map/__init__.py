"""posegraph-map: factor-graph refinement of robot-arm RGB-D wall scans."""

__version__ = "0.1.0"
