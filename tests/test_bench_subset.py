"""benchmarks.subset: every k-th capture of a session, a valid session of the same scene."""

from __future__ import annotations

import pytest

from benchmarks.subset import main, write_subset
from posegraph_map.session import load_session


def test_every_kth_capture_is_a_loadable_session_with_the_same_ids_and_images(tiny_session, tmp_path):
    src = tiny_session(n_captures=7)
    assert write_subset(src, tmp_path / "sub", 3) == 3
    full, sub = load_session(src), load_session(tmp_path / "sub")
    assert [c.id for c in sub.captures] == [c.id for c in full.captures][::3]
    assert sub.camera == full.camera and sub.stations.keys() == full.stations.keys()
    for c in sub.captures:
        assert (sub.read_color(c) == full.read_color(full.capture_by_id(c.id))).all()
        assert (sub.read_depth(c) == full.read_depth(full.capture_by_id(c.id))).all()


def test_a_non_empty_out_or_a_bad_step_is_refused(tiny_session, tmp_path, capsys):
    src = tiny_session(n_captures=3)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("mine")
    assert main([str(src), str(tmp_path / "busy")]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "busy" / "x").read_text() == "mine"
    with pytest.raises(ValueError):
        write_subset(src, tmp_path / "new", 0)
