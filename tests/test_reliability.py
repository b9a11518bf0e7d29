"""Lose nothing: Ctrl-C and SIGKILL during ``run``, the session folder never written, deterministic outputs, the cache.

- Ctrl-C (SIGINT to the process group, as a terminal sends it): exit 130, no traceback, the
  temporary folder removed, no OUT;
- SIGKILL: no OUT; the next run removes the dead run's ``.OUT.tmp-PID`` and succeeds;
- the session folder's checksum is the same before and after failed and successful runs;
- 1 or 2 workers, reruns, cold or warm front-end cache: byte-identical ``qr_map.csv``,
  ``cameras.csv``, ``hand_eye.yaml`` and ``report.json`` (timings and cache counters aside);
  ``map.ply`` within ``MAP_TOLERANCE_M``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from posegraph_map import cli
from small_scenes import write_small_scenario

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BYTE_IDENTICAL = ("qr_map.csv", "cameras.csv", "hand_eye.yaml")
REPORT_TIMING_KEYS = ("timings_s", "total_s", "front_end_per_capture_s", "cache")
MAP_TOLERANCE_M = 1e-6  # map.ply: the same number of points, each within this of the other run's
FAST = ["--set", "output.recording=false", "--set", "output.wall_map=false"]


def checksum(root: Path) -> dict[str, tuple]:
    import hashlib

    return {str(p.relative_to(root)): (p.stat().st_mode, p.stat().st_size, p.stat().st_mtime_ns, hashlib.sha1(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run_cli(*argv: str) -> int:
    return cli.main([str(a) for a in argv])


# --------------------------------------------------------------------------- interruption


@pytest.fixture(scope="module")
def slow_session(tmp_path_factory) -> Path:
    """A session that takes a few seconds to run: 40 captures of 320x240 (random texture, a tilted plane)."""
    from conftest import make_tiny_session

    return make_tiny_session(tmp_path_factory.mktemp("interrupt") / "session", n_captures=40, n_stations=2, width=320, height=240)


def _start_run(session: Path, out: Path, tmp_path: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-m", "posegraph_map.cli", "run", str(session), "--out", str(out), "--quiet", "--set", "workers=2"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=tmp_path,
        # as from a terminal: SIGINT handled (a shell's background job would inherit it ignored, and so would the run)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_temporary(proc: subprocess.Popen, out: Path, timeout_s: float = 120.0) -> Path:
    tmp = out.parent / f".{out.name}.tmp-{proc.pid}"
    deadline = time.monotonic() + timeout_s
    while not tmp.exists():
        assert proc.poll() is None, f"run ended before it could be interrupted: {proc.communicate()}"
        assert time.monotonic() < deadline, "the run never created its temporary folder"
        time.sleep(0.05)
    time.sleep(1.0)  # into the front-end: the worker pool is busy
    assert proc.poll() is None, "run ended before it could be interrupted"
    return tmp


def test_ctrl_c_exits_130_without_traceback_and_removes_the_temporary_folder(slow_session, tmp_path):
    before = checksum(slow_session)
    out = tmp_path / "out"
    proc = _start_run(slow_session, out, tmp_path)
    tmp = _wait_for_temporary(proc, out)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == "aborted"
    assert not tmp.exists() and not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == []
    assert checksum(slow_session) == before


def test_after_sigkill_the_next_run_removes_the_dead_runs_temporary_and_succeeds(slow_session, tmp_path):
    before = checksum(slow_session)
    out = tmp_path / "out"
    proc = _start_run(slow_session, out, tmp_path)
    tmp = _wait_for_temporary(proc, out)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert tmp.is_dir() and not out.exists()  # the litter a killed run leaves
    # a temporary of a live process (this test's parent) is left alone
    live = tmp_path / f".out.tmp-{os.getppid()}"
    live.mkdir()
    assert _run_cli("run", slow_session, "--out", out, "--quiet", *FAST) == 0
    assert not tmp.exists() and live.is_dir()
    assert (out / "report.json").is_file()
    assert checksum(slow_session) == before


# --------------------------------------------------------------------------- determinism and the cache


def _small_scene(folder: Path) -> Path:
    return write_small_scenario(folder / "scene.yaml", "paper-determinism", 6)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from posegraph_map.simulator import simulate

    base = tmp_path_factory.mktemp("determinism")
    simulate(_small_scene(base), base / "session", seed=3)
    return base / "session"


def _report_without_timings(out: Path) -> str:
    report = json.loads((out / "report.json").read_text())
    for key in REPORT_TIMING_KEYS:
        report.pop(key, None)
    return json.dumps(report, indent=1, sort_keys=True)


def _map_points(out: Path) -> np.ndarray:
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(out / "map.ply")).points)


def test_outputs_are_identical_with_1_or_2_workers_across_reruns_and_from_the_cache(scene, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    before = checksum(scene)
    runs = {
        "1 worker, no cache": ["--set", "workers=1", "--no-cache"],
        "2 workers, cold cache": ["--set", "workers=2"],
        "2 workers, warm cache": ["--set", "workers=2"],
        "2 workers, rerun, no cache": ["--set", "workers=2", "--no-cache"],
    }
    outs = {}
    for k, (name, args) in enumerate(runs.items()):
        outs[name] = tmp_path / f"out{k}"
        assert _run_cli("run", scene, "--out", outs[name], "--quiet", *FAST, *args) == 0, name
    assert checksum(scene) == before
    reference = outs["1 worker, no cache"]
    for name, out in outs.items():
        for file in BYTE_IDENTICAL:
            assert (out / file).read_bytes() == (reference / file).read_bytes(), f"{name}: {file}"
        assert _report_without_timings(out) == _report_without_timings(reference), name
        a, b = _map_points(out), _map_points(reference)
        assert a.shape == b.shape and len(a) > 1000, name
        assert np.max(np.abs(a - b)) <= MAP_TOLERANCE_M, name  # point for point: the map is written sorted
        assert (out / "map.ply").read_bytes() == (reference / "map.ply").read_bytes(), name
    cache = {name: json.loads((out / "report.json").read_text()).get("cache", {}) for name, out in outs.items()}
    n_captures = sum(1 for _ in (scene / "captures.csv").open()) - 1
    assert cache["2 workers, cold cache"] == {"enabled": True, "hits": 0, "misses": n_captures}
    assert cache["2 workers, warm cache"] == {"enabled": True, "hits": n_captures, "misses": 0}
    assert cache["1 worker, no cache"] == {"enabled": False}


def test_a_worker_that_dies_does_not_end_the_run(tiny_session, monkeypatch, caplog):
    """BrokenProcessPool (a worker killed, out of memory, a crash in native code) is no answer: the parent finishes."""
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session
    from posegraph_map.stages import front_end as fe

    session = load_session(tiny_session(n_captures=8, width=64, height=48))
    parent = os.getpid()
    compute = fe.FrontEndWorker._compute

    def dies_in_a_worker(self, capture, *args):
        if os.getpid() != parent and capture.id == 5:
            os._exit(9)  # like the OOM killer: no exception, no cleanup
        return compute(self, capture, *args)

    monkeypatch.setattr(fe.FrontEndWorker, "_compute", dies_in_a_worker)
    cfg = PipelineConfig(workers=2, cache={"enabled": False})
    with caplog.at_level("WARNING"):
        front = fe.run_front_end(session, cfg, Progress())
    assert list(front) == [c.id for c in session.captures]  # every capture, in capture order
    assert "worker process died" in caplog.text
    serial = fe.run_front_end(session, cfg.model_copy(update={"workers": 1}), Progress())
    assert [fe_.valid_depth_fraction for fe_ in front.values()] == [fe_.valid_depth_fraction for fe_ in serial.values()]
