"""Worker process pools that stop cleanly: Ctrl-C reaches only the parent, nothing queued runs after it.

A terminal's Ctrl-C sends SIGINT to the whole foreground process group: without care every
worker prints its own ``KeyboardInterrupt`` traceback, and leaving the executor's ``with``
block waits for every queued task. ``process_pool`` makes the workers ignore SIGINT (the
parent alone handles it) and, when the block is left by an exception, cancels what has not
started before waiting for the tasks in flight.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator


def _init_worker(initializer: Callable | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """A forked ``ProcessPoolExecutor`` whose workers ignore SIGINT; queued tasks are cancelled on any exception."""
    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("fork"), initializer=_init_worker, initargs=(initializer, initargs)
    )
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    else:
        pool.shutdown(wait=True)
