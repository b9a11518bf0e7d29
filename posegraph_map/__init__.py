"""posegraph-map: factor-graph refinement of robot-arm RGB-D wall scans."""

import os

# One BLAS thread per process, unless the caller chose otherwise. The pipeline already runs one task per core
# (``config.workers`` processes), so numpy's OpenBLAS pool (one thread per core by default) only oversubscribes the
# machine: on the 211-capture ``large``, ``python -m benchmarks.graph_stage`` took 11.7-12.5 CPU s with one thread
# against 13.9-17.1 with two, at load 2-4 (BENCHMARKS.md, "Sixth round, the factor-graph stage"). It also makes the
# estimates independent of the machine's core count: a threaded BLAS sums in a different order, which moved poses by
# up to 2.5e-8 m. Read by OpenBLAS when it loads, so it takes effect only where numpy is imported after this package
# (every ``posegraph-map`` command, the tests, the executors' workers); ``OPENBLAS_NUM_THREADS`` set beforehand wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
