"""Issue 16's floor: every image read and zxing-cpp run once on each colour image, nothing more."""

from __future__ import annotations

import posegraph_map.qr.opencv_decoder as opencv_decoder
import posegraph_map.qr.zxing_decoder as zxing_decoder
from benchmarks.point import measure_floor


def test_floor_runs_zxing_once_per_capture_and_no_opencv(tiny_session, monkeypatch):
    root = tiny_session(n_captures=4)
    calls = {"zxing": 0, "opencv": 0}
    read_qr = zxing_decoder.read_qr

    def counted_read_qr(*args, **kwargs):
        calls["zxing"] += 1
        return read_qr(*args, **kwargs)

    def no_opencv(*args, **kwargs):
        calls["opencv"] += 1
        return []

    monkeypatch.setattr(zxing_decoder, "read_qr", counted_read_qr)
    monkeypatch.setattr(opencv_decoder, "detect_and_decode", no_opencv)
    floor = measure_floor(root, workers=1)
    assert floor["captures"] == 4
    assert calls == {"zxing": 4, "opencv": 0}
    assert floor["floor_s"] > 0 and floor["codes_decoded"] >= 0
