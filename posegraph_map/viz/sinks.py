"""Where a recording goes: ``make_recorder`` maps a mode to a ``Recorder``.

The one place that picks between ``NullRecorder`` (``recorder``) and ``RerunRecorder``
(``rerun_recorder``, imported only when a recording is made); neither of those imports this.
"""

from __future__ import annotations

from pathlib import Path

from posegraph_map.viz.recorder import NullRecorder, Recorder, RecorderMode


def make_recorder(
    mode: RecorderMode = "save",
    path: Path | str | None = None,
    url: str | None = None,
    application_id: str = "posegraph-map",
    **options,
) -> Recorder:
    """The recorder for a mode.

    ``save`` needs ``path`` (the .rrd file, e.g. ``OUT/recording.rrd``); ``connect`` uses
    ``url`` (default: rerun's local viewer, ``rerun+http://127.0.0.1:9876/proxy``);
    ``spawn`` starts a native viewer; ``serve`` hosts a gRPC server and a web viewer;
    ``none`` returns a ``NullRecorder``. In the live modes a ``path`` also saves a copy.
    Extra keyword ``options`` go to ``RerunRecorder`` (e.g. ``image_scale=0.5``).
    """
    if mode == "none":
        return NullRecorder()
    if mode not in ("save", "spawn", "connect", "serve"):
        raise ValueError(f"unknown recorder mode {mode!r}: use save, spawn, connect, serve or none")
    if mode == "save" and path is None:
        raise ValueError("recorder mode 'save' needs a path for the .rrd file")
    from posegraph_map.viz.rerun_recorder import RerunRecorder

    return RerunRecorder(
        mode=mode, path=None if path is None else Path(path), url=url, application_id=application_id, **options
    )
