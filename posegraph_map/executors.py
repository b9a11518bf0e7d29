"""Where the per-capture and per-pair work runs: a local process pool or Ray tasks.

One small interface, ``Executor.map(fn, items, chunksize=..., on_done=...)``: ``fn(item)`` for
every item, the results in the order of ``items``, ``on_done(k)`` after each chunk of ``k``
items (progress). ``fn`` is shipped to the workers once per map, not once per item: the local
executor forks with ``fn`` in place (copy-on-write, nothing pickled), the Ray executor puts it
in the object store (``ray.put``) and each task fetches it (zero-copy for numpy arrays).

An error a worker raises on purpose (``InputError``, ``RotationError``: bad user input)
reaches the caller as itself, with its one-line message, whichever executor ran it.

``map(..., alongside=f)`` also runs ``f()`` in a thread of this process while the items are
worked on (after the local workers have been forked, so no fork sees that thread) and waits for
it before returning: the pipeline imports the later stages' heavy modules there while the
front-end's workers run (``posegraph_map.prefetch``).

``imap`` is the streaming form (an ordered iterator with at most ``window`` chunks in flight);
the local executor runs it in this process, as the stages always did.
"""

from __future__ import annotations

import contextlib
import functools
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Protocol

from posegraph_map.errors import InputError, PosegraphMapError, RotationError
from posegraph_map.workers import WorkerPool

OnDone = Callable[[int], None] | None

_USER_ERRORS = (PosegraphMapError, RotationError)


class Executor(Protocol):
    """Runs ``fn`` over items, results in order (see the module docstring)."""

    name: str
    workers: int

    def map(
        self, fn: Callable[[Any], Any], items: Iterable, chunksize: int | None = None, on_done: OnDone = None,
        alongside: Callable[[], None] | None = None,
    ) -> list: ...

    def imap(self, fn: Callable[[Any], Any], items: Iterable, chunksize: int = 1, window: int = 4) -> Iterator: ...


def _chunks(items: Sequence, size: int) -> list[list]:
    return [list(items[k : k + size]) for k in range(0, len(items), size)]


@contextlib.contextmanager
def _thread_alongside(alongside: Callable[[], None] | None) -> Iterator[None]:
    """``alongside()`` in a daemon thread for the duration of the block, joined at its end (errors are its own)."""
    if alongside is None:
        yield
        return
    thread = threading.Thread(target=alongside, name="posegraph-map-alongside", daemon=True)
    thread.start()
    try:
        yield
    finally:
        thread.join()


def default_chunksize(n: int, workers: int) -> int:
    """About four chunks per worker, at most 8 items each (the front-end's old pool setting)."""
    return max(1, min(8, n // (4 * max(workers, 1))))


# --------------------------------------------------------------------------- local

class LocalExecutor:
    """A forked process pool of ``workers`` processes; in this process when ``workers`` is 1
    or there are fewer than ``min_parallel`` items (starting processes would cost more)."""

    name = "local"

    def __init__(self, workers: int = 2, min_parallel: int = 4):
        self.workers = max(1, int(workers))
        self.min_parallel = min_parallel

    def map(
        self, fn: Callable[[Any], Any], items: Iterable, chunksize: int | None = None, on_done: OnDone = None,
        alongside: Callable[[], None] | None = None,
    ) -> list:
        """``fn`` over ``items`` in order; ``alongside`` runs only when there are worker processes (in this
        process it would just take turns with ``fn``: the caller's later imports do that work anyway)."""
        items = list(items)
        if self.workers <= 1 or len(items) < self.min_parallel:
            out = []
            for item in items:
                out.append(fn(item))
                if on_done is not None:
                    on_done(1)
            return out
        size = chunksize or default_chunksize(len(items), self.workers)
        # fn is forked into each worker process, which keeps it (workers.WorkerPool); Ctrl-C reaches only this process
        with WorkerPool(self.workers, args=(fn,)) as pool, _thread_alongside(alongside):  # started after the fork
            return pool.map(items, size, on_done)

    def imap(self, fn: Callable[[Any], Any], items: Iterable, chunksize: int = 1, window: int = 4) -> Iterator:
        return map(fn, items)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- Ray


def ray_available() -> bool:
    """True when the optional ``ray`` package (``pip install 'posegraph-map[ray]'``) imports."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def ray_driver_running() -> bool:
    """True when this process is a Ray driver (``ray.init`` ran and not shut down); never imports ray itself."""
    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized()


def default_local_executor(workers: int, min_parallel: int = 4) -> LocalExecutor:
    """The stages' executor when none is given: ``workers`` forked processes, but this process alone beside a
    running Ray driver (its client threads are no state to copy into a child: a fork there can hang or crash)."""
    return LocalExecutor(1 if ray_driver_running() else workers, min_parallel=min_parallel)


@functools.lru_cache(maxsize=4)
def _ray_function(ref) -> Callable:
    """The map's function, fetched and unpickled once per Ray worker process, not once per task.

    A top-level ObjectRef argument is resolved (fetched and unpickled) by Ray for every task; the function of a
    stage carries the stage's whole state (the session's captures, the configuration, the ICP and fusion stages'
    inputs), so with one capture per task its unpickling grew with the session and ran once per capture. The task
    gets the reference boxed in a list (Ray leaves a reference inside a list unresolved) and resolves it here: a
    memo of an immutable object (what a reference names in Ray's store never changes), the last four maps' kept."""
    import ray

    return ray.get(ref)


def _ray_chunk(box: list, chunk: list) -> list:
    fn = _ray_function(box[0])
    return [fn(item) for item in chunk]


class RayExecutor:
    """Ray tasks (one CPU each) on a local Ray started here, or on the cluster at ``address``.

    ``address=None`` joins a Ray already initialised in this process, else starts a local one
    (``num_cpus`` CPUs, default all); ``address='auto'`` or ``'ray://host:10001'`` or
    ``'host:6379'`` joins a running cluster (``ray start --head`` on the head node). Every node
    needs the same posegraph-map installed and must see the session folder at the same path.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        if not ray_available():
            raise InputError(None, "--executor ray needs the optional package ray: pip install 'posegraph-map[ray]'")
        import ray

        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is None:
                kwargs["num_cpus"] = num_cpus
            try:
                ray.init(address=address, **kwargs)
            except ConnectionError as err:
                raise InputError(None, f"cannot reach the Ray cluster at {address!r}: {err}") from None
            self._started = True
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(num_cpus=1, max_retries=0)(_ray_chunk)

    def _submit(self, fn_ref, chunks: list[list]) -> list:
        return [self._task.remote([fn_ref], chunk) for chunk in chunks]  # boxed: see _ray_function

    def _get(self, ref):
        import ray

        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as err:
            cause = getattr(err, "cause", None)
            if isinstance(cause, _USER_ERRORS):
                raise cause from None  # the worker's one-line message, not a remote traceback
            raise

    def map(
        self, fn: Callable[[Any], Any], items: Iterable, chunksize: int | None = None, on_done: OnDone = None,
        alongside: Callable[[], None] | None = None,
    ) -> list:
        import ray

        items = list(items)
        if not items:
            return []
        size = chunksize or default_chunksize(len(items), self.workers)
        fn_ref = ray.put(fn)
        refs = self._submit(fn_ref, _chunks(items, size))
        out = []
        with _thread_alongside(alongside):
            for ref in refs:  # in order; later chunks keep running meanwhile (on an error they finish unread)
                chunk = self._get(ref)
                out.extend(chunk)
                if on_done is not None:
                    on_done(len(chunk))
        return out

    def imap(self, fn: Callable[[Any], Any], items: Iterable, chunksize: int = 1, window: int = 4) -> Iterator:
        import ray

        chunks = _chunks(list(items), max(1, chunksize))
        fn_ref = ray.put(fn)
        in_flight: list = []
        next_chunk = 0
        while next_chunk < len(chunks) or in_flight:
            while next_chunk < len(chunks) and len(in_flight) < max(1, window):
                in_flight += self._submit(fn_ref, [chunks[next_chunk]])
                next_chunk += 1
            yield from self._get(in_flight.pop(0))

    def close(self) -> None:
        """Shut down the local Ray this executor started (not a cluster it joined)."""
        import ray

        if self._started and ray.is_initialized():
            ray.shutdown()
        self._started = False


def make_executor(name: str, workers: int = 2, ray_address: str | None = None) -> LocalExecutor | RayExecutor:
    """``--executor local|ray`` as an executor; ``ray_address`` only with ``ray``."""
    if name == "local":
        if ray_address is not None:
            raise InputError(None, "--ray-address needs --executor ray")
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(ray_address)
    raise InputError(None, f"--executor {name!r}: choose 'local' or 'ray'")
