"""Worker processes that hold their own state and stop cleanly.

``WorkerPool`` starts ``workers`` processes; each builds one worker object once
(``make_worker(*args)``, the pool's initializer) and keeps it in its own loop, then calls it on
the chunks of items it is sent: the state a task needs travels with the worker process, never
through a module global. With ``fork`` (the default) ``make_worker`` and ``args`` reach the
children in place (copy-on-write, nothing pickled: the clouds of every capture cost nothing to
hand over); with ``spawn`` they are pickled once per process. Results come back in the order
of the items.

A terminal's Ctrl-C sends SIGINT to the whole foreground process group: the workers ignore it
(the parent alone handles it) and, when the parent leaves by an exception, nothing queued is
started and the workers are stopped (SIGTERM), the chunks in flight lost. (Waiting for them
instead could hang: an interrupt inside ``recv_bytes`` of a large answer leaves the pipe
mid-message, and a worker blocked writing an answer nobody reads never ends.) A worker that dies (killed, out of memory, a
crash in native code) raises ``BrokenProcessPool`` in the parent, as ``concurrent.futures`` does.
A worker's exception reaches the parent as itself when it pickles (``InputError`` does).

``process_pool`` is the same SIGINT rule for a plain ``ProcessPoolExecutor``.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
import signal
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.connection import Connection, wait
from typing import Any


def _same(fn: Callable) -> Callable:
    """``make_worker`` of a pool whose worker is a callable built in the parent."""
    return fn


class WorkerFailed(RuntimeError):
    """A worker's exception that could not be pickled back: its type, message and traceback as text."""


def _reply(conn: Connection, k: int, ok: bool, value: Any) -> None:
    try:
        data = pickle.dumps((k, ok, value))
    except Exception:  # an unpicklable result or exception: say what it was
        text = "".join(traceback.format_exception(value)) if isinstance(value, BaseException) else f"unpicklable result {type(value)!r}"
        data = pickle.dumps((k, False, WorkerFailed(text)))
    conn.send_bytes(data)


def _serve(make_worker: Callable, args: tuple, tasks: Connection, results: Connection) -> None:
    """A worker process: build the worker once, then call it on every chunk until told to stop (None)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        fn = make_worker(*args)
    except BaseException as err:
        fn, failure = None, err
    while True:
        try:
            task = tasks.recv()
        except EOFError:  # the parent is gone
            return
        if task is None:
            return
        k, chunk = task
        if fn is None:
            _reply(results, k, False, failure)
            continue
        try:
            _reply(results, k, True, [fn(item) for item in chunk])
        except BaseException as err:
            _reply(results, k, False, err)


class _Worker:
    def __init__(self, ctx, make_worker: Callable, args: tuple):
        self.tasks_r, self.tasks = ctx.Pipe(duplex=False)
        self.results, self.results_w = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_serve, args=(make_worker, args, self.tasks_r, self.results_w), daemon=True)
        self.process.start()
        self.tasks_r.close()
        self.results_w.close()
        self.busy: int | None = None  # the chunk in flight


class WorkerPool:
    """``workers`` processes, each holding the object ``make_worker(*args)`` built in it (see the module docstring)."""

    def __init__(self, workers: int, make_worker: Callable = _same, args: tuple = (), start_method: str = "fork"):
        ctx = multiprocessing.get_context(start_method)
        self._workers = [_Worker(ctx, make_worker, args) for _ in range(max(1, int(workers)))]
        self._closed = False

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def imap_chunks(self, chunks: Iterable[list]) -> Iterator[list]:
        """Each chunk's results (a list), in the order of ``chunks``; chunks are read as workers free up."""
        pending = iter(chunks)
        exhausted = False
        done: dict[int, list] = {}
        next_out = sent = 0
        try:
            while True:
                for w in self._workers:
                    if w.busy is None and not exhausted:
                        chunk = next(pending, None)
                        if chunk is None:
                            exhausted = True
                            break
                        w.tasks.send((sent, list(chunk)))
                        w.busy, sent = sent, sent + 1
                while next_out in done:
                    yield done.pop(next_out)
                    next_out += 1
                if exhausted and next_out == sent:
                    return
                self._collect(done)
        except BaseException:
            self.terminate()
            raise

    def _collect(self, done: dict[int, list]) -> None:
        """Wait for at least one worker to answer (or die)."""
        busy = [w for w in self._workers if w.busy is not None]
        ready = wait([w.results for w in busy] + [w.process.sentinel for w in busy])
        for w in busy:
            if w.results in ready:
                try:
                    data = w.results.recv_bytes()
                except EOFError:
                    raise self._broken(w) from None
                try:
                    k, ok, value = pickle.loads(data)
                except Exception as err:  # e.g. an exception class that does not rebuild from its pickle
                    k, ok, value = w.busy, False, WorkerFailed(f"a worker's answer could not be read back: {err!r}")
                w.busy = None
                if not ok:
                    raise value
                done[k] = value
            elif w.process.sentinel in ready and not w.results.poll():
                raise self._broken(w)

    def _broken(self, w: _Worker) -> BrokenProcessPool:
        w.busy = None
        self.terminate()
        return BrokenProcessPool(f"a worker process ended abruptly (exit code {w.process.exitcode})")

    def map(self, items: Iterable, chunksize: int = 1, on_done: Callable[[int], None] | None = None) -> list:
        """The worker's result for every item, in order; ``on_done(k)`` after each chunk of ``k`` items."""
        items = list(items)
        size = max(1, int(chunksize))
        out: list = []
        for chunk in self.imap_chunks(items[k : k + size] for k in range(0, len(items), size)):
            out.extend(chunk)
            if on_done is not None:
                on_done(len(chunk))
        return out

    def imap(self, items: Iterable, chunksize: int = 1) -> Iterator:
        """The worker's result for every item, in order, as they come."""
        batch: list = []

        def chunks():
            for item in items:
                batch.append(item)
                if len(batch) == chunksize:
                    yield batch.copy()
                    batch.clear()
            if batch:
                yield batch.copy()

        for chunk in self.imap_chunks(chunks()):
            yield from chunk

    def terminate(self) -> None:
        for w in self._workers:
            if w.process.is_alive():
                w.process.terminate()
        self._join()

    def close(self) -> None:
        """Tell every worker to stop and wait for it."""
        for w in self._workers:
            with contextlib.suppress(OSError):
                w.tasks.send(None)
        self._join()

    def _join(self) -> None:
        """Wait for every worker to end, reading and dropping any answer still coming.

        Whatever the bookkeeping knew when the parent left (a chunk sent just before Ctrl-C and
        not yet marked busy, a consumer that left ``imap`` between two results), a worker blocked
        writing an answer larger than the pipe's buffer would otherwise never reach its stop
        message, and joining it would wait for ever.
        """
        if self._closed:
            return
        alive = list(self._workers)
        reading = {id(w.results): w.results for w in alive}
        while alive:
            ready = wait([w.process.sentinel for w in alive] + list(reading.values()))
            for conn in [c for c in reading.values() if c in ready]:
                try:
                    conn.recv_bytes()
                except (EOFError, OSError):  # the worker closed its end: nothing more will come
                    del reading[id(conn)]
            for w in [w for w in alive if w.process.sentinel in ready]:
                w.process.join()
                alive.remove(w)
                reading.pop(id(w.results), None)
        for w in self._workers:
            w.tasks.close()
            w.results.close()
        self._closed = True


def _ignore_sigint(initializer: Callable | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """A forked ``ProcessPoolExecutor`` whose workers ignore SIGINT; queued tasks are cancelled on any exception."""
    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("fork"), initializer=_ignore_sigint, initargs=(initializer, initargs)
    )
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    else:
        pool.shutdown(wait=True)
