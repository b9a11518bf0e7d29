"""Wall-clock and memory per stage: a Progress that timestamps stages, an RSS sampler thread.

tracemalloc is far too slow for numpy-heavy code, so memory is the resident set size:
``psutil`` samples this process plus its children (the front-end's worker processes) every
``interval_s``; ``resource.getrusage`` gives the kernel's own peak (``ru_maxrss``) for this
process and, separately, for its largest waited-for child.
"""

from __future__ import annotations

import os
import resource
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator

from posegraph_map.progress import Advance, Progress

try:  # psutil is optional: without it only ru_maxrss is reported
    import psutil
except ImportError:  # pragma: no cover - depends on the environment
    psutil = None

_MAXRSS_UNIT = 1 if sys.platform == "darwin" else 1024  # ru_maxrss is KiB on Linux, bytes on macOS


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its finished children so far.

    Unlike wall-clock time this hardly changes when other processes compete for the cores.
    """
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def maxrss_mb() -> dict[str, float]:
    """Kernel peak RSS (MB) of this process and of its largest finished child."""
    self_b = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * _MAXRSS_UNIT
    child_b = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * _MAXRSS_UNIT
    return {"self_mb": self_b / 2**20, "children_mb": child_b / 2**20}


class MemorySampler:
    """Samples RSS (this process + its live children) in a daemon thread."""

    def __init__(self, interval_s: float = 0.05, pss_interval_s: float | None = None):
        self.interval_s = interval_s
        self.samples: list[tuple[float, float]] = []  # (perf_counter time, MB)
        # PSS (proportional set size: a page shared by k processes counts 1/k in each) every pss_interval_s:
        # forked workers share the parent's pages, which the RSS sum counts once per process. Reading
        # /proc/PID/smaps_rollup costs ~15 ms a process, so it is sampled more rarely than the RSS (None: not at all).
        self.pss_interval_s = pss_interval_s
        self.pss_samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc = psutil.Process() if psutil is not None else None

    def rss_mb(self) -> float:
        if self._proc is None:
            return float("nan")
        total = 0
        try:
            total += self._proc.memory_info().rss
            for child in self._proc.children(recursive=True):
                try:
                    total += child.memory_info().rss
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            return float("nan")
        return total / 2**20

    def pss_mb(self) -> float:
        """PSS (MB) of this process and its live children, from /proc/PID/smaps_rollup (Linux; NaN elsewhere)."""
        if self._proc is None:
            return float("nan")
        try:
            pids = [self._proc.pid] + [c.pid for c in self._proc.children(recursive=True)]
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            return float("nan")
        total_kb, seen = 0, False
        for pid in pids:
            try:
                with open(f"/proc/{pid}/smaps_rollup") as fh:
                    for line in fh:
                        if line.startswith("Pss:"):
                            total_kb += int(line.split()[1])
                            seen = True
                            break
            except OSError:  # a worker that ended meanwhile, or no /proc
                continue
        return total_kb / 1024 if seen else float("nan")

    def _run(self) -> None:
        next_pss = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            self.samples.append((now, self.rss_mb()))
            if self.pss_interval_s is not None and now >= next_pss:
                self.pss_samples.append((now, self.pss_mb()))
                next_pss = now + self.pss_interval_s
            self._stop.wait(self.interval_s)

    def __enter__(self) -> "MemorySampler":
        if self._proc is not None:
            self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.samples.append((time.perf_counter(), self.rss_mb()))
        if self.pss_interval_s is not None:
            self.pss_samples.append((time.perf_counter(), self.pss_mb()))

    def peak_pss_mb(self) -> float:
        vals = [mb for _, mb in self.pss_samples if mb == mb]
        return max(vals) if vals else float("nan")

    def peak_mb(self, start: float | None = None, end: float | None = None) -> float:
        vals = [mb for t, mb in self.samples if (start is None or t >= start) and (end is None or t <= end) and mb == mb]
        return max(vals) if vals else float("nan")


@dataclass
class StageRecord:
    name: str
    start: float
    end: float = float("nan")
    cpu_start: float = 0.0
    cpu_end: float = float("nan")

    @property
    def seconds(self) -> float:
        return self.end - self.start


@dataclass
class StageProgress(Progress):
    """A Progress that records when each pipeline stage starts and ends (and shows nothing)."""

    stages: list[StageRecord] = field(default_factory=list)

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Advance]:
        rec = StageRecord(name, time.perf_counter(), cpu_start=cpu_s())
        self.stages.append(rec)
        try:
            yield lambda n=1: None
        finally:
            rec.end = time.perf_counter()
            rec.cpu_end = cpu_s()

    def table(self, sampler: MemorySampler | None = None) -> list[dict]:
        """Per stage: seconds and (with a sampler) peak RSS in MB during the stage."""
        rows = []
        for r in self.stages:
            row = {"stage": r.name, "seconds": r.seconds, "cpu_s": r.cpu_end - r.cpu_start}
            if sampler is not None:
                row["peak_rss_mb"] = sampler.peak_mb(r.start, r.end + sampler.interval_s)
            rows.append(row)
        return rows
