"""Executors: the local process pool and Ray tasks give the same results, in order, and the same errors.

The Ray tests start one local Ray (2 CPUs, no dashboard) for the module and skip cleanly when
ray is not installed (``pip install 'posegraph-map[ray]'``; ``make test`` installs it).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from posegraph_map import cli
from posegraph_map.errors import InputError
from posegraph_map.executors import LocalExecutor, make_executor, ray_available
from small_scenes import write_small_scenario


def _square_or_fail(x: int) -> int:
    if x == 13:
        raise InputError(f"/data/{x}.png", "cannot be read as an image", f"capture {x}")
    return x * x


def _slow_first(x: int) -> int:
    import time

    time.sleep(0.05 if x == 0 else 0.0)  # the first result finishes last: order must still hold
    return -x


@pytest.mark.parametrize("workers", [1, 2])
def test_local_map_keeps_order_and_counts_progress(workers):
    done = []
    out = LocalExecutor(workers).map(_slow_first, range(20), chunksize=3, on_done=done.append)
    assert out == [-x for x in range(20)]
    assert sum(done) == 20


def test_local_worker_error_reaches_the_caller_as_the_same_one_line_input_error():
    with pytest.raises(InputError) as err:
        LocalExecutor(2).map(_square_or_fail, range(20), chunksize=2)
    assert str(err.value) == "/data/13.png: capture 13: cannot be read as an image"
    assert err.value.where == "capture 13"


def test_executor_choice_errors_are_one_line():
    with pytest.raises(InputError, match="choose 'local' or 'ray'"):
        make_executor("spark")
    with pytest.raises(InputError, match="--ray-address needs --executor ray"):
        make_executor("local", ray_address="auto")


def test_cli_refuses_an_unknown_executor(tiny_session, tmp_path, capsys):
    session = tiny_session()
    assert cli.main(["run", str(session), "--out", str(tmp_path / "out"), "--quiet", "--executor", "spark"]) == 2
    assert "choose 'local' or 'ray'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_run_many_refuses_two_sessions_of_the_same_name(tiny_session, tmp_path, capsys):
    a = tiny_session("a/wall")
    b = tiny_session("b/wall")
    assert cli.main(["run-many", str(a), str(b), "--out-root", str(tmp_path / "maps"), "--quiet"]) == 2
    assert "same folder name" in capsys.readouterr().err
    assert not (tmp_path / "maps").exists()


# --------------------------------------------------------------------------- Ray

ray_only = pytest.mark.skipif(not ray_available(), reason="ray is not installed (pip install 'posegraph-map[ray]')")


@pytest.fixture(scope="module")
def local_ray():
    if not ray_available():
        pytest.skip("ray is not installed")
    import sys

    import ray
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray's workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@ray_only
def test_ray_map_and_imap_keep_order(local_ray):
    ex = make_executor("ray")
    done = []
    assert ex.map(_slow_first, range(20), chunksize=3, on_done=done.append) == [-x for x in range(20)]
    assert sum(done) == 20
    assert list(ex.imap(_slow_first, range(9), chunksize=2, window=2)) == [-x for x in range(9)]
    assert ex.workers == 2
    ex.close()  # joined a Ray it did not start: leaves it running
    assert local_ray.is_initialized()


class _Unpickled:
    """A map function that says which unpickled copy of itself ran an item (a new token per unpickling)."""

    def __init__(self):
        self.token = "parent"

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        import uuid

        self.token = uuid.uuid4().hex

    def __call__(self, x):
        import os

        return os.getpid(), self.token, -x


@ray_only
def test_ray_unpickles_a_maps_function_once_per_worker_not_once_per_task(local_ray):
    ex = make_executor("ray")
    out = ex.map(_Unpickled(), range(24), chunksize=1)  # 24 tasks on 2 workers
    assert [r[2] for r in out] == [-x for x in range(24)]
    pids, tokens = {r[0] for r in out}, {r[1] for r in out}
    assert len(tokens) == len(pids) < 24  # one copy per worker process (was one per task: 24)
    again = ex.map(_Unpickled(), range(6), chunksize=1)  # a new map's function is fetched anew
    assert not tokens & {r[1] for r in again}


@ray_only
def test_ray_worker_error_reaches_the_caller_as_the_same_one_line_input_error(local_ray):
    with pytest.raises(InputError) as err:
        make_executor("ray").map(_square_or_fail, range(20), chunksize=2)
    assert type(err.value) is InputError
    assert str(err.value) == "/data/13.png: capture 13: cannot be read as an image"


@ray_only
def test_ray_cli_run_reports_a_bad_image_as_the_local_executor_does(local_ray, tiny_session, tmp_path, capsys):
    session = tiny_session(n_captures=6)
    (session / "color" / "0004.png").write_bytes(b"not a png")
    messages = []
    for executor in ("local", "ray"):
        out = tmp_path / f"out-{executor}"
        assert cli.main(["run", str(session), "--out", str(out), "--quiet", "--executor", executor]) == 2
        messages.append(capsys.readouterr().err.strip())
        assert not out.exists()
    assert messages[0] == messages[1]
    assert "0004.png" in messages[1] and "\n" not in messages[1]


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    """The paper wall cut down (codes >= 40 mm, 4 far captures a station, 640x480), simulated once."""
    from posegraph_map.simulator import simulate

    base = tmp_path_factory.mktemp("ray-scan")
    path = write_small_scenario(base / "paper-ray.yaml", "paper-ray", 4)
    session = base / "wall_a"
    simulate(path, session, seed=5)
    out = base / "local"
    assert cli.main(["run", str(session), "--out", str(out), "--quiet", "--executor", "local"]) == 0
    return session, out


def _points_sorted(ply):
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(ply))
    p, c = np.asarray(pc.points), np.asarray(pc.colors)
    order = np.lexsort(p.T)
    return p[order], c[order]


@ray_only
@pytest.mark.slow
def test_run_many_on_ray_writes_what_run_writes_locally(local_ray, small_scan, tmp_path):
    session, local_out = small_scan
    twin = tmp_path / "wall_b"
    shutil.copytree(session, twin)
    root = tmp_path / "maps"
    assert cli.main(["run-many", str(session), str(twin), "--out-root", str(root), "--quiet", "--executor", "ray"]) == 0
    local_qr = (local_out / "qr_map.csv").read_bytes()
    assert local_qr.count(b"\n") > 3  # codes were mapped
    for name in ("wall_a", "wall_b"):
        out = root / name
        assert (out / "qr_map.csv").read_bytes() == local_qr  # byte for byte
        for f in ("cameras.csv", "hand_eye.yaml"):
            assert (out / f).read_bytes() == (local_out / f).read_bytes(), f
        # map.ply: the same points and colours; open3d's hash map decides their order
        (p_ray, c_ray), (p_loc, c_loc) = _points_sorted(out / "map.ply"), _points_sorted(local_out / "map.ply")
        assert len(p_loc) > 1000
        np.testing.assert_array_equal(p_ray, p_loc)
        np.testing.assert_array_equal(c_ray, c_loc)
