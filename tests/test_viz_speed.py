"""Recording + wall map of a demo-sized run stay a small share of the run time."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from benchmarks.viz_bench import run_benchmark

log = logging.getLogger(__name__)


@pytest.mark.slow
def test_recording_and_wall_map_of_25_captures_and_300k_points_are_fast(tmp_path):
    result = run_benchmark(tmp_path, n_captures=25, n_points=300_000)
    log.info("viz benchmark: %s", result)
    # Measured 0.9-1.5 s on 2 idle cores (see the report); 8 s leaves room for a busy CI machine.
    assert result["total_s"] < 8.0, result
    assert result["recording_mb"] < 40.0, result
    assert 1500 <= result["wall_map_px"][0] <= 3000
    from rerun.chunk import RrdReader

    summary = RrdReader(tmp_path / "recording.rrd").store().summary()
    rows = sum(int(line.split("rows=")[1].split()[0]) for line in summary.splitlines()
               if line.startswith("/world/camera/image ") and "capture" in line)
    assert rows == 25
    assert np.isfinite(result["wall_map_s"])
