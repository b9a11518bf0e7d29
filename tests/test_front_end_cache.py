"""The front-end cache: keys, atomic entries, broken entries, the size cap, where it lives."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from posegraph_map.front_end_cache import FrontEndCache, code_version, default_cache_root


def test_key_depends_on_every_input_and_nothing_else():
    base = FrontEndCache.key(3, b"colour", b"depth", "camera+config+code")
    assert base == FrontEndCache.key(3, b"colour", b"depth", "camera+config+code")
    others = {
        FrontEndCache.key(4, b"colour", b"depth", "camera+config+code"),
        FrontEndCache.key(3, b"colouR", b"depth", "camera+config+code"),
        FrontEndCache.key(3, b"colour", b"depth!", "camera+config+code"),
        FrontEndCache.key(3, b"colour", b"depth", "camera+config+code2"),
        FrontEndCache.key(3, b"colourd", b"epth", "camera+config+code"),  # bytes moved across the boundary
    }
    assert base not in others and len(others) == 5


def test_round_trip_and_a_broken_entry_is_a_miss(tmp_path):
    cache = FrontEndCache(tmp_path)
    value = {"points": np.arange(12, dtype=np.float32).reshape(4, 3), "codes": ["A", "B"]}
    key = FrontEndCache.key(0, b"c", b"d", "x")
    assert cache.load(key) is None and cache.misses == 1
    cache.store(key, value)
    back = cache.load(key)
    assert cache.hits == 1 and back["codes"] == ["A", "B"]
    np.testing.assert_array_equal(back["points"], value["points"])
    assert [p.name for p in cache.path(key).parent.iterdir()] == [cache.path(key).name]  # no temporary left
    cache.path(key).write_bytes(b"\x80\x05 truncated")
    assert cache.load(key) is None and cache.misses == 2


def test_size_cap_evicts_least_recently_used(tmp_path):
    cache = FrontEndCache(tmp_path, max_size_mb=0.25)  # 256 KiB
    keys = [FrontEndCache.key(k, b"c", b"d", "x") for k in range(6)]
    for k, key in enumerate(keys):
        cache.store(key, bytes(64 * 1024))  # 64 KiB each: 384 KiB in all, over the cap
        t = time.time() - 100 + k
        os.utime(cache.path(key), (t, t))
    t = time.time()
    os.utime(cache.path(keys[0]), (t, t))  # the oldest write was used last: it stays
    removed = cache.evict()
    assert removed == 3
    assert cache.size_bytes() <= 0.8 * cache.max_size_bytes
    assert [cache.path(k).exists() for k in keys] == [True, False, False, False, True, True]
    assert cache.evict() == 0


def test_cache_lives_under_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_root() == tmp_path / "xdg" / "posegraph-map"
    assert FrontEndCache().folder == tmp_path / "xdg" / "posegraph-map" / "front-end"
    monkeypatch.setenv("XDG_CACHE_HOME", "")
    assert default_cache_root() == Path.home() / ".cache" / "posegraph-map"


def test_tests_never_use_the_real_home_cache():
    # conftest points XDG_CACHE_HOME at a temporary folder for the whole test session
    assert not str(default_cache_root()).startswith(str(Path.home() / ".cache"))


def test_code_version_is_stable_and_short():
    assert code_version() == code_version() and len(code_version()) == 16


# --------------------------------------------------------------------------- through `run`

FAST = ["--quiet", "--set", "output.recording=false", "--set", "output.wall_map=false", "--set", "workers=1"]


def _run(session: Path, out: Path, *extra: str) -> dict:
    import json

    from posegraph_map import cli

    assert cli.main(["run", str(session), "--out", str(out), *FAST, *extra]) == 0
    return json.loads((out / "report.json").read_text())


def test_a_new_back_end_setting_reuses_the_front_end_and_a_new_qr_setting_does_not(tiny_session, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    session = tiny_session(n_captures=5, width=64, height=48)
    first = _run(session, tmp_path / "a")
    assert first["cache"] == {"enabled": True, "hits": 0, "misses": 5}
    assert len(list((tmp_path / "cache" / "posegraph-map" / "front-end").glob("*/*.pkl"))) == 5
    assert _run(session, tmp_path / "b", "--set", "backend.robust_kernel=cauchy")["cache"] == {"enabled": True, "hits": 5, "misses": 0}
    assert _run(session, tmp_path / "c", "--set", "qr.decode.try_rotate=false")["cache"] == {"enabled": True, "hits": 0, "misses": 5}
    # the front-end read back from the cache gives the same answer as the one computed
    assert _run(session, tmp_path / "d")["cache"]["hits"] == 5
    assert (tmp_path / "a" / "cameras.csv").read_bytes() == (tmp_path / "d" / "cameras.csv").read_bytes()


def test_no_cache_neither_reads_nor_writes(tiny_session, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    session = tiny_session(n_captures=4, width=64, height=48)
    assert _run(session, tmp_path / "a", "--no-cache")["cache"] == {"enabled": False}
    assert not (tmp_path / "cache").exists()


def test_a_run_that_failed_half_way_resumes_from_the_cache(tiny_session, tmp_path, monkeypatch, capsys):
    from posegraph_map import cli

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    session = tiny_session(n_captures=5, width=64, height=48)
    good = (session / "color" / "0004.png").read_bytes()
    (session / "color" / "0004.png").write_bytes(good[:100])  # the last capture cannot be read: the run stops there
    assert cli.main(["run", str(session), "--out", str(tmp_path / "a"), *FAST]) == 2
    assert "color/0004.png" in capsys.readouterr().err and not (tmp_path / "a").exists()
    (session / "color" / "0004.png").write_bytes(good)
    assert _run(session, tmp_path / "b")["cache"] == {"enabled": True, "hits": 4, "misses": 1}


def test_the_size_cap_holds_after_a_run(tiny_session, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    session = tiny_session(n_captures=5, width=64, height=48)
    _run(session, tmp_path / "a", "--set", "cache.max_size_mb=0.001")  # about 1 kB: smaller than one entry
    assert FrontEndCache(tmp_path / "cache" / "posegraph-map").size_bytes() <= 1024 * 1024 * 0.001
