"""The posegraph-map benchmark: accuracy against baselines, scaling, and the decode floor.

``python -m benchmarks`` (or ``posegraph-map bench``) simulates what it needs into a cache
folder, runs every method side by side on the same data in one process, runs the scaling
points in subprocesses (so their memory peaks are separate), and writes BENCHMARKS.md with
its plots under docs/benchmarks/.
"""

import posegraph_map  # noqa: F401,E402  (first, before any benchmark module imports numpy: the one-BLAS-thread default)
