"""benchmarks.front_end_parts: every part timed on every capture asked for."""

from __future__ import annotations

import numpy as np

from benchmarks.front_end_parts import measure


def test_front_end_parts_times_every_part(tiny_session):
    out = measure(tiny_session(), repeat=1, every=2)
    assert out["captures"] >= 1
    assert set(out["cpu_s"]) == {"worker", "decode", "qr", "cloud", "cloud_blocks", "cloud_normals", "fusion_frame"}
    assert all(np.isfinite(s) for s in out["cpu_s"].values())
