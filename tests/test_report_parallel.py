"""report.json's accuracy: the two methods scored on two forked processes give the figures of one process."""

from __future__ import annotations

import json

import pytest
from small_scenes import write_small_scenario

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_paper_run(tmp_path_factory):
    from posegraph_map.pipeline import run
    from posegraph_map.simulator import simulate

    base = tmp_path_factory.mktemp("report-parallel")
    simulate(write_small_scenario(base / "paper-small.yaml", "paper-small", 6), base / "session", seed=5)
    return base / "session", run(base / "session", base / "out")


def test_parallel_accuracy_equals_the_serial_one(small_paper_run, monkeypatch):
    from posegraph_map import evaluation as ev
    from posegraph_map.session import load_truth
    from posegraph_map.stages.report import accuracy, json_default

    reads, scenes = [], []  # in this process (a forked task's own appends stay in it)
    real_read, real_of = ev.WallMesh.read, ev.WallTruth.of
    monkeypatch.setattr(ev.WallMesh, "read", classmethod(lambda cls, *a, **k: reads.append(1) or real_read(*a, **k)))
    monkeypatch.setattr(ev.WallTruth, "of", classmethod(lambda cls, *a, **k: scenes.append(1) or real_of(*a, **k)))

    session, result = small_paper_run
    assert result.config.workers >= 2
    truth = load_truth(session)
    forked = accuracy(result, truth)
    assert (len(reads), len(scenes)) == (1, 0)  # the wall read once here, each forked task building its own scene
    serial = accuracy(result.__class__(**{**result.__dict__, "config": result.config.model_copy(update={"workers": 1})}),
                      truth)
    assert (len(reads), len(scenes)) == (2, 1)  # serially one read and one scene for both methods (before: two each)
    assert forked["posegraph_map"]["map"]["points"] > 0 and forked["paper_method"]["qr"]["codes_found"] > 0
    assert json.dumps(forked, default=json_default, sort_keys=True) == json.dumps(serial, default=json_default, sort_keys=True)
