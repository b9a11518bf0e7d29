"""Inspection: the rerun recording, the unrolled wall map and the terminal summary.

Only ``rerun_recorder`` imports rerun; ``wall_map`` draws with OpenCV; ``summary`` prints
with rich. Importing this package imports none of the heavy engines.
"""

from posegraph_map.viz.recorder import NullRecorder, Recorder, RecorderMode
from posegraph_map.viz.sinks import make_recorder

__all__ = ["NullRecorder", "Recorder", "RecorderMode", "make_recorder"]
