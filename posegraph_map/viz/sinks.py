"""Where a recording goes: ``make_recorder`` maps a mode to a ``Recorder``.

The one place that picks between ``NullRecorder`` (``recorder``) and ``RerunRecorder``
(``rerun_recorder``, imported only when a recording is made); neither of those imports this.
"""

from __future__ import annotations

from collections.abc import Callable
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


class DeferredRecorder:
    """A ``Recorder`` made by ``factory()`` on its first call, not before.

    ``run`` saves its recording through one: rerun is then imported (~2 s) when fusion logs the
    first capture (by then ``posegraph_map.prefetch`` has imported it beside the front-end's
    workers), not at start-up, and no rerun thread exists while the front-end and ICP workers
    are forked. Closing one that never logged makes the recorder and closes it (the file exists).
    """

    def __init__(self, factory: Callable[[], Recorder]):
        self._factory = factory
        self._recorder: Recorder | None = None

    def _get(self) -> Recorder:
        if self._recorder is None:
            self._recorder = self._factory()
        return self._recorder

    def __getattr__(self, name: str):
        if name.startswith("log_") or name == "close":
            return getattr(self._get(), name)
        raise AttributeError(name)
