"""workers.WorkerPool: each process builds its worker once and keeps it; results in order; failures reach the parent."""

from __future__ import annotations

import os
import threading
from concurrent.futures.process import BrokenProcessPool

import pytest

from posegraph_map.workers import WorkerFailed, WorkerPool


class _Tagged:
    """A worker that says which process and which object answered."""

    def __init__(self, offset: int):
        self.offset = offset

    def __call__(self, x: int) -> tuple[int, int, int]:
        return os.getpid(), id(self), x + self.offset


def test_each_process_builds_its_worker_once_and_keeps_it():
    with WorkerPool(2, _Tagged, (100,)) as pool:
        out = pool.map(range(40), chunksize=3)
    assert [v for _, _, v in out] == [x + 100 for x in range(40)]  # in order
    pids = {pid for pid, _, _ in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    for pid in pids:  # one worker object per process, for every chunk it ran
        assert len({obj for p, obj, _ in out if p == pid}) == 1


def _unpicklable_error(x: int) -> int:
    if x == 3:
        err = ValueError("cannot read this")
        err.lock = threading.Lock()  # an attribute pickle refuses
        raise err
    return x


def test_an_exception_that_does_not_pickle_arrives_as_its_text():
    with WorkerPool(2, args=(_unpicklable_error,)) as pool, pytest.raises(WorkerFailed, match="ValueError: cannot read this"):
        pool.map(range(8), chunksize=1)


def _dies_on_5(x: int) -> int:
    if x == 5:
        os._exit(9)
    return x


def test_a_worker_that_dies_raises_broken_process_pool():
    with WorkerPool(2, args=(_dies_on_5,)) as pool, pytest.raises(BrokenProcessPool, match="exit code 9"):
        pool.map(range(10), chunksize=1)


def test_streaming_imap_keeps_order():
    with WorkerPool(2, args=(abs,)) as pool:
        assert list(pool.imap((-x for x in range(7)), chunksize=2)) == list(range(7))



def _big_answer(x: int) -> bytes:
    return bytes(1_000_000)  # far larger than a pipe's buffer: the worker blocks writing it until it is read


def _close_with_an_unrecorded_chunk_in_flight() -> None:
    # what a Ctrl-C between sending a chunk and recording it as busy leaves (white box: the
    # race is a few bytecodes wide); close() must still end every worker
    pool = WorkerPool(2, args=(_big_answer,))
    pool._workers[0].tasks.send((0, [0]))
    pool.close()


def _consumer_leaves_between_two_results() -> None:
    with WorkerPool(2, args=(_big_answer,)) as pool:
        for _ in pool.imap(range(4), chunksize=1):
            raise KeyboardInterrupt


def _ends_within(target, timeout_s: float = 60.0) -> bool:
    import multiprocessing

    def child():
        try:
            target()
        except KeyboardInterrupt:
            pass
        os._exit(0)

    proc = multiprocessing.get_context("fork").Process(target=child)
    proc.start()
    proc.join(timeout=timeout_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
        return False
    return proc.exitcode == 0


def test_close_reads_away_an_answer_nobody_waited_for():
    # The Ctrl-C test of test_reliability hung about one run in three: the parent joined a worker
    # that was blocked writing a 1 MB front-end answer nobody was going to read.
    assert _ends_within(_close_with_an_unrecorded_chunk_in_flight)


def test_leaving_imap_between_two_results_closes_the_pool():
    assert _ends_within(_consumer_leaves_between_two_results)
