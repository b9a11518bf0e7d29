"""The front-end's per-capture work shared between its parts (stages/front_end.py): one depth histogram a capture."""

from __future__ import annotations

import numpy as np

import posegraph_map.backend.fusion_frame as fusion_frame_module
import posegraph_map.depth_codes as depth_codes
from posegraph_map.backend.fusion_frame import fusion_frame
from posegraph_map.clouds.prepare import prepare_cloud
from posegraph_map.config import PipelineConfig
from posegraph_map.session import load_session
from posegraph_map.stages.front_end import FrontEndWorker


def test_one_depth_histogram_a_capture_and_the_same_cloud_and_fusion_frame(tiny_session, monkeypatch):
    session = load_session(tiny_session())
    cfg = PipelineConfig()
    calls = []
    real = depth_codes.depth_code_histogram
    counted = lambda d: calls.append(1) or real(d)  # noqa: E731
    for module in (depth_codes, fusion_frame_module):
        monkeypatch.setattr(module, "depth_code_histogram", counted)
    out = FrontEndWorker(session, cfg)(0)
    assert len(calls) == 1  # the cloud's median and the fusion frame's depths read the front-end's histogram
    for module in (depth_codes, fusion_frame_module):
        monkeypatch.setattr(module, "depth_code_histogram", real)

    capture = session.captures[0]
    color, depth = session.decode_images(capture, *session.read_image_bytes(capture))
    assert out.valid_depth_fraction == np.count_nonzero(depth) / depth.size
    alone = prepare_cloud(depth, session.camera, color, cfg.clouds)  # each computes its own histogram
    for name in ("points", "normals", "colors"):
        np.testing.assert_array_equal(getattr(out.cloud, name), getattr(alone, name))
    assert out.cloud.median_depth_m == alone.median_depth_m
    frame = fusion_frame(color, depth, session.camera, cfg.fusion)
    assert out.fusion_frame.stride == frame.stride and out.fusion_frame.median_depth_m == frame.median_depth_m
    np.testing.assert_array_equal(out.fusion_frame.depth, frame.depth)
    np.testing.assert_array_equal(out.fusion_frame.color, frame.color)
