"""The one stopwatch of the pipeline: ``with timed(timings, "icp_s"): ...``."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator


@contextmanager
def timed(timings: dict[str, float], key: str) -> Iterator[None]:
    """Store the wall seconds the block took in ``timings[key]`` (also when it raises)."""
    t = time.perf_counter()
    try:
        yield
    finally:
        timings[key] = time.perf_counter() - t
