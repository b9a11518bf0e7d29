"""Import the later stages' heavy modules while the front-end's worker processes run.

A ``run`` imports open3d (fusion, ~2.5 s: it pulls in plotly and dash), rerun (the recording,
~2 s), gtsam and scipy.sparse (the graph, ~0.5 s) and the evaluation only when a stage first
needs them, in this process, with the second core idle. ``pipeline.refine`` imports them
(``import_all(later_stage_modules(...))``) in the background while the front-end's workers decode images (``executors.map(...,
alongside=...)`` starts it after the workers are forked and joins it before the stage ends, so
no later fork sees the thread): their import time then shares the cores with the workers
instead of adding to the wall time. Importing changes no result: the stages import the same
modules themselves, and an import that fails here fails again, with its real error, where the
stage needs it.
"""

from __future__ import annotations

import importlib
import logging

log = logging.getLogger(__name__)

GRAPH_AND_FUSION = (
    "posegraph_map.backend.graph",  # gtsam, scipy.sparse
    "posegraph_map.arm_model",
    "posegraph_map.backend.fusion",  # open3d
    "posegraph_map.viz.wall_map",
    "posegraph_map.viz.summary",
)
RECORDING = ("posegraph_map.viz.rerun_recorder",)  # rerun
EVALUATION = ("posegraph_map.evaluation",)


def later_stage_modules(recording: bool, evaluation: bool) -> tuple[str, ...]:
    """The modules a ``run`` imports after its front-end: the graph and fusion always, rerun when it records,
    the evaluation when the session has ``truth/``."""
    return GRAPH_AND_FUSION + (RECORDING if recording else ()) + (EVALUATION if evaluation else ())


def import_all(names: tuple[str, ...]) -> list[str]:
    """Import every module of ``names``; returns those that failed (their stage reports the error)."""
    failed = []
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as err:  # noqa: BLE001 - the stage that needs it raises the real error
            log.debug("prefetching %s failed: %r", name, err)
            failed.append(name)
    return failed

