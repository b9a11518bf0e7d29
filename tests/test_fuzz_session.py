"""Property-based fuzzing of the session reader and of ``run`` (hypothesis; mutations in ``session_mutations.py``).

Every mutant of a small valid session is either accepted and read exactly like the clean one
(where the change is meaningless), or refused with exit status 2 and one line on stderr that
names the broken file, with no traceback and nothing written (the session folder's checksum is
the same before and after, and ``run`` leaves no OUT and no temporary folder).

Profiles (``HYPOTHESIS_PROFILE``):

- ``ci`` (default): derandomized, a few examples per mutation kind; about 300-400 examples;
- ``nightly``: random seeds, 200 examples per kind, 20 full runs per kind:
  ``HYPOTHESIS_PROFILE=nightly python -m pytest tests/test_fuzz_session.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import os
import shutil
import stat
import tempfile
import traceback
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from session_mutations import MUTATIONS, REFUSE, SAME, SAME_GEOMETRY, N_CAPTURES

from posegraph_map import cli
from posegraph_map.errors import InputError
from posegraph_map.session import load_session, validate_session

_COMMON = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.differing_executors])
settings.register_profile("ci", max_examples=6, derandomize=True, **_COMMON)
settings.register_profile("nightly", max_examples=200, derandomize=False, **_COMMON)
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
FUZZ = settings.get_profile(PROFILE if PROFILE in ("ci", "nightly") else "ci")
RUNS_PER_KIND = {"ci": 1, "nightly": 20}.get(PROFILE, 1)
# Fast pipeline settings for the full runs: the tiny session has no QR codes worth decoding.
RUN_ARGS = ["--quiet", "--set", "output.recording=false", "--set", "output.wall_map=false", "--set", "workers=2"]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    from conftest import make_tiny_session

    base = tmp_path_factory.mktemp("fuzz")
    return make_tiny_session(base / "clean", n_captures=N_CAPTURES, n_stations=2, with_joints=True, width=48, height=36)


@contextlib.contextmanager
def mutant_copy(clean: Path):
    folder = Path(tempfile.mkdtemp(prefix="mutant-", dir=clean.parent))
    root = folder / "session"
    shutil.copytree(clean, root, symlinks=True)
    try:
        yield root
    finally:
        for dirpath, dirnames, filenames in os.walk(folder):  # a mutant may have taken read permission away
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                if not p.is_symlink():
                    os.chmod(p, 0o755)
        shutil.rmtree(folder)


def checksum(root: Path) -> dict[str, tuple]:
    """Name, type, mode and content hash of everything under ``root`` (links not followed)."""
    out = {}
    paths = [root] + ([Path(d) / n for d, ds, fs in os.walk(root) for n in ds + fs] if root.is_dir() else [])
    for p in paths:
        st_ = os.lstat(p)
        entry: tuple = (stat.S_IFMT(st_.st_mode), stat.S_IMODE(st_.st_mode), st_.st_size, st_.st_mtime_ns)
        if stat.S_ISLNK(st_.st_mode):
            entry += (os.readlink(p),)
        elif stat.S_ISREG(st_.st_mode) and os.access(p, os.R_OK):
            entry += (hashlib.sha1(p.read_bytes()).hexdigest(),)
        out[str(p.relative_to(root.parent))] = entry
    return out


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``posegraph-map ARGV`` in this process: (exit status, stdout, stderr); an escaping exception fails the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli.main(argv)
        except BaseException:  # noqa: BLE001 - a traceback for user input is the bug this suite looks for
            pytest.fail(f"posegraph-map {' '.join(argv[:1])} raised instead of exiting 2:\n{traceback.format_exc()}")
    return rc, out.getvalue(), err.getvalue()


def fingerprint(root: Path, with_images: bool = True) -> dict:
    """What the session means: camera, arm, poses (FK for joints: a whole turn changes nothing), stations, images."""
    session = load_session(root)
    summary = validate_session(session)
    arm = session.load_arm() if session.has_joints else None
    fp = {
        "camera": dataclasses.astuple(session.camera),
        "orientation": session.orientation,
        "T_hand_camera": session.T_hand_camera,
        "stations": {s.id: (s.T_world_base, s.sigma_translation_m, s.sigma_rotation_rad) for s in session.stations.values()},
        "captures": [(c.id, c.station, c.time_s, c.T_base_hand, None if arm is None else arm.forward(c.joints_rad))
                     for c in session.captures],
        "summary": {k: v for k, v in summary.items() if k != "name"},
    }
    if with_images:
        fp["images"] = [(hashlib.sha1(session.read_color(c).tobytes()).hexdigest(), hashlib.sha1(session.read_depth(c).tobytes()).hexdigest())
                        for c in session.captures]
    return fp


def assert_same(a, b, where: str = "") -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=where)
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{k}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def assert_refused(rc: int, err: str, files: tuple[str, ...], mutation: str) -> str:
    lines = err.strip().splitlines()
    assert rc == 2, f"{mutation}: exit {rc}, stderr {err!r}"
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{mutation}: not one error line: {err!r}"
    assert any(f in lines[0] for f in files), f"{mutation}: {lines[0]!r} names none of {files}"
    return lines[0]


def test_the_catalogue_has_at_least_40_kinds():
    names = [m.name for m in MUTATIONS]
    assert len(names) == len(set(names)) and len(names) >= 40
    assert {m.name for m in MUTATIONS if m.touches_images} >= {"image-truncated", "colour-jpeg", "depth-8-bit"}


@pytest.mark.parametrize("mutation", MUTATIONS, ids=[m.name for m in MUTATIONS])
@FUZZ
@given(data=st.data())
def test_mutant_is_read_like_the_clean_session_or_refused_in_one_line(clean, clean_fingerprint, mutation, data):
    with mutant_copy(clean) as root:
        expect = mutation.apply(root, data.draw)
        before = checksum(root)
        rc, out, err = run_cli(["validate", str(root)])
        assert checksum(root) == before, f"{mutation.name}: validate changed the session folder"
        if expect.outcome == REFUSE:
            line = assert_refused(rc, err, expect.files, mutation.name)
            with pytest.raises(InputError) as info:  # the library raises the specific error the CLI printed
                validate_session(load_session(root))
            assert line == f"error: {info.value}"
        else:
            assert rc == 0 and out.strip().endswith("ok"), f"{mutation.name}: refused a valid session: {err!r}"
            got = fingerprint(root, with_images=expect.outcome == SAME)
            want = clean_fingerprint if expect.outcome == SAME else {k: v for k, v in clean_fingerprint.items() if k != "images"}
            assert_same(got, want, mutation.name)


@pytest.fixture(scope="module")
def clean_fingerprint(clean) -> dict:
    return fingerprint(clean)


# --------------------------------------------------------------------------- the full run

RUN_KINDS = [m for m in MUTATIONS if m.touches_images] + [
    m for m in MUTATIONS if m.name in ("csv-multi-turn-joint", "csv-crlf", "bom", "csv-joints-degrees", "fs-symlink-loop", "yaml-tag")
]
OUTPUTS_COMPARED = ("qr_map.csv", "cameras.csv", "hand_eye.yaml")


@pytest.fixture(scope="module")
def clean_run(clean) -> dict[str, str]:
    out = clean.parent / "clean-out"
    rc, _, err = run_cli(["run", str(clean), "--out", str(out), *RUN_ARGS])
    assert rc == 0, err
    return {name: (out / name).read_text() for name in OUTPUTS_COMPARED}


def _numbers(text: str) -> list:
    out = []
    for token in text.replace(",", " ").replace("[", " ").replace("]", " ").split():
        try:
            out.append(float(token))
        except ValueError:
            out.append(token)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("mutation", RUN_KINDS, ids=[m.name for m in RUN_KINDS])
@settings(FUZZ, max_examples=RUNS_PER_KIND)
@given(data=st.data())
def test_run_on_a_mutant_gives_the_clean_outputs_or_exit_2_and_no_out(clean, clean_run, mutation, data):
    with mutant_copy(clean) as root:
        expect = mutation.apply(root, data.draw)
        before = checksum(root)
        out = root.parent / "out"
        rc, _, err = run_cli(["run", str(root), "--out", str(out), *RUN_ARGS])
        assert checksum(root) == before, f"{mutation.name}: run changed the session folder"
        leftovers = [p.name for p in root.parent.iterdir() if p.name.startswith(".out.")]
        assert leftovers == [], f"{mutation.name}: temporaries left beside OUT: {leftovers}"
        if expect.outcome == REFUSE:
            assert_refused(rc, err, expect.files, mutation.name)
            assert not out.exists(), f"{mutation.name}: OUT written for a refused session"
        else:
            assert rc == 0, f"{mutation.name}: run refused a valid session: {err!r}"
            if expect.outcome == SAME:
                for name in OUTPUTS_COMPARED:
                    got, want = _numbers((out / name).read_text()), _numbers(clean_run[name])
                    assert len(got) == len(want), name
                    for g, w in zip(got, want):
                        assert (g == pytest.approx(w, abs=1e-7)) if isinstance(w, float) else g == w, f"{mutation.name}: {name}"
            else:
                assert expect.outcome == SAME_GEOMETRY and (out / "cameras.csv").is_file()
