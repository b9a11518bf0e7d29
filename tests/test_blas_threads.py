"""posegraph_map caps numpy's OpenBLAS pool at one thread per process unless the caller set OPENBLAS_NUM_THREADS."""

import ctypes
import glob
import os
import subprocess
import sys

import pytest

PROBE = """
import {first}, numpy, glob, os, ctypes
libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), '..', 'numpy.libs', '*openblas*'))
get = getattr(ctypes.CDLL(libs[0]), 'scipy_openblas_get_num_threads64_')
print(os.environ['OPENBLAS_NUM_THREADS'], get())
"""


def _bundled_openblas() -> bool:
    import numpy

    libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs", "*openblas*"))
    return bool(libs) and hasattr(ctypes.CDLL(libs[0]), "scipy_openblas_get_num_threads64_")


def _probe(env_value, first="posegraph_map"):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if env_value is not None:
        env["OPENBLAS_NUM_THREADS"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE.format(first=first)], env=env, capture_output=True, text=True, check=True).stdout
    setting, threads = out.split()
    return setting, int(threads)


@pytest.mark.skipif(not _bundled_openblas(), reason="numpy without its bundled scipy-openblas")
def test_one_blas_thread_by_default_and_the_callers_choice_kept():
    assert _probe(None) == ("1", 1)
    if (os.cpu_count() or 1) >= 2:
        assert _probe("2") == ("2", 2)


@pytest.mark.skipif(not _bundled_openblas(), reason="numpy without its bundled scipy-openblas")
def test_the_benchmarks_and_this_test_process_get_one_thread_too():
    # every benchmark module is imported through benchmarks/__init__, which imports posegraph_map before numpy
    assert _probe(None, first="benchmarks") == ("1", 1)
    if "OPENBLAS_NUM_THREADS" not in os.environ or os.environ["OPENBLAS_NUM_THREADS"] == "1":
        import numpy

        lib = ctypes.CDLL(glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs", "*openblas*"))[0])
        assert lib.scipy_openblas_get_num_threads64_() == 1  # conftest imports posegraph_map before numpy
