"""Start-up overlap: the later stages' imports run beside the front-end's workers, the recorder is made late.

``Executor.map(alongside=...)`` runs its callable in a thread only once the workers are forked and
has joined it when ``map`` returns; ``DeferredRecorder`` makes its recorder on the first call;
``prefetch.import_all`` reports the modules it could not import instead of raising.
"""

from __future__ import annotations

import os
import sys
import threading

import pytest

from posegraph_map.executors import LocalExecutor
from posegraph_map.prefetch import import_all, later_stage_modules
from posegraph_map.viz.recorder import NullRecorder
from posegraph_map.viz.sinks import DeferredRecorder


def _pid_and_square(x: int) -> tuple[int, int]:
    return os.getpid(), x * x


def _thread_names() -> set[str]:
    return {t.name for t in threading.enumerate()}


def test_alongside_runs_in_this_process_while_forked_workers_work_and_is_joined_on_return():
    seen = []

    def alongside():
        seen.append((os.getpid(), threading.current_thread().name))

    out = LocalExecutor(2).map(_pid_and_square, range(12), chunksize=2, alongside=alongside)
    assert [sq for _, sq in out] == [x * x for x in range(12)]
    assert {pid for pid, _ in out} - {os.getpid()}, "the items ran in forked workers"
    assert seen == [(os.getpid(), "posegraph-map-alongside")]  # once, here, in its own thread
    assert "posegraph-map-alongside" not in _thread_names()  # joined before map returned


def test_alongside_is_not_run_without_worker_processes():
    seen = []
    out = LocalExecutor(1).map(_pid_and_square, range(6), alongside=lambda: seen.append(1))
    assert [sq for _, sq in out] == [x * x for x in range(6)]
    assert seen == []  # in this process it would only take turns with the items


def test_alongside_is_joined_when_a_worker_raises():
    from posegraph_map.errors import InputError

    def fail_on_three(x):
        if x == 3:
            raise InputError("/data/3.png", "cannot be read as an image")
        return x

    release = threading.Event()
    with pytest.raises(InputError):
        LocalExecutor(2).map(fail_on_three, range(8), chunksize=1, alongside=lambda: release.wait(0.2))
    assert "posegraph-map-alongside" not in _thread_names()


def test_import_all_imports_and_names_what_failed():
    name = "posegraph_map.no_such_module_for_this_test"
    failed = import_all(("json", name))
    assert failed == [name]
    assert "json" in sys.modules


def test_later_stage_modules_follow_the_run():
    plain = later_stage_modules(recording=False, evaluation=False)
    full = later_stage_modules(recording=True, evaluation=True)
    assert "posegraph_map.backend.fusion" in plain and "posegraph_map.backend.graph" in plain
    assert "posegraph_map.viz.rerun_recorder" not in plain and "posegraph_map.evaluation" not in plain
    assert set(full) - set(plain) == {"posegraph_map.viz.rerun_recorder", "posegraph_map.evaluation"}
    assert import_all(full) == []  # every name is a module of this package


class _Counting(NullRecorder):
    def __init__(self, calls: list):
        self.calls = calls

    def log_summary(self, markdown) -> None:
        self.calls.append(("summary", markdown))

    def close(self) -> None:
        self.calls.append(("close", None))


def test_deferred_recorder_makes_its_recorder_on_the_first_call_only():
    made, calls = [], []

    def factory():
        made.append(1)
        return _Counting(calls)

    rec = DeferredRecorder(factory)
    assert made == []
    rec.log_summary("# run")
    rec.log_summary("# again")
    rec.close()
    assert made == [1]
    assert calls == [("summary", "# run"), ("summary", "# again"), ("close", None)]
    with pytest.raises(AttributeError):
        rec.not_a_recorder_method  # noqa: B018


def test_deferred_recorder_closed_unused_still_makes_and_closes_its_recorder():
    made, calls = [], []
    rec = DeferredRecorder(lambda: made.append(1) or _Counting(calls))
    rec.close()
    assert made == [1] and calls == [("close", None)]
