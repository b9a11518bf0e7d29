"""A resumable on-disk cache of per-capture front-end results.

A capture's front-end result (decoded QR codes, the prepared cloud, the valid-depth fraction)
depends only on its two image files, the camera, the front-end configuration and the code
that computes it. So each result is stored under a key that hashes exactly those: the image
*bytes* (a renamed or copied session still hits, an edited image misses), the capture id, the
intrinsics, the QR and cloud configuration, and a code version (the source of the front-end
modules and the versions of the libraries that decode). A rerun after a crash, or with another
back-end setting, reads the finished captures back instead of recomputing them; each entry is
written (atomically) as soon as its capture is done, so an interrupted run loses only the
captures in flight.

Where: ``$XDG_CACHE_HOME/posegraph-map/front-end`` (default ``~/.cache/posegraph-map/front-end``).
The folder is capped (``max_size_mb``): after a run the least recently used entries go first.
Entries are pickles written by this package into the user's own cache folder; a file that
does not load (truncated, another Python) is ignored and replaced.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import pickle
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

SUBFOLDER = "front-end"
SUFFIX = ".pkl"
# The modules whose code decides a front-end result (their source is part of every key).
FRONT_END_SOURCES = ("qr", "clouds", "session.py", "datatypes.py", "geometry.py", "front_end_cache.py")


def default_cache_root() -> Path:
    """``$XDG_CACHE_HOME/posegraph-map``, or ``~/.cache/posegraph-map`` when XDG_CACHE_HOME is unset or empty."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "posegraph-map"


@functools.lru_cache(maxsize=1)
def code_version(extra_sources: tuple[str, ...] = ()) -> str:
    """A hash of the front-end's source files and of the decoding libraries' versions."""
    import cv2
    import numpy as np

    import posegraph_map

    package = Path(posegraph_map.__file__).parent
    h = hashlib.sha256(f"posegraph-map {posegraph_map.__version__}; opencv {cv2.__version__}; numpy {np.__version__}".encode())
    try:
        import zxingcpp

        h.update(f"; zxing-cpp {getattr(zxingcpp, '__version__', '?')}".encode())
    except ImportError:  # pragma: no cover - a dependency
        pass
    for name in FRONT_END_SOURCES + tuple(extra_sources):
        root = package / name
        files = sorted(root.rglob("*.py")) if root.is_dir() else [root]
        for f in files:
            h.update(str(f.relative_to(package)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


class FrontEndCache:
    """Per-capture front-end results in ``root/front-end``, one pickle per key."""

    def __init__(self, root: str | Path | None = None, max_size_mb: float = 2048.0):
        self.folder = (Path(root) if root is not None else default_cache_root()) / SUBFOLDER
        self.max_size_bytes = int(max_size_mb * 1024 * 1024)
        self.hits = 0
        self.misses = 0

    @staticmethod
    def key(capture_id: int, color_bytes: bytes, depth_bytes: bytes, context: str) -> str:
        """``context``: the camera, the front-end configuration and the code version, as text."""
        h = hashlib.sha256()
        for part in (str(capture_id).encode(), context.encode(), color_bytes, depth_bytes):
            h.update(len(part).to_bytes(8, "little"))  # length-prefixed: no two inputs give the same stream
            h.update(part)
        return h.hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}{SUFFIX}"

    def load(self, key: str):
        """The stored result, or None (missing or unreadable: then it is recomputed and replaced)."""
        path = self.path(key)
        try:
            with open(path, "rb") as fh:
                value = pickle.load(fh)
        except FileNotFoundError:
            self.misses += 1
            return None
        except Exception as err:  # noqa: BLE001 - any broken entry is just a miss
            log.warning("ignoring unreadable front-end cache entry %s: %s", path, err)
            self.misses += 1
            return None
        try:
            os.utime(path)  # least recently used goes first when the folder is over its cap
        except OSError:
            pass
        self.hits += 1
        return value

    def store(self, key: str, value) -> None:
        """Write one entry whole or not at all (a temporary file, then a rename); a full disk only logs."""
        path = self.path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".part")
            try:
                with os.fdopen(fd, "wb") as fh:
                    pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError as err:
            log.warning("could not write the front-end cache entry %s: %s", path, err)

    def size_bytes(self) -> int:
        return sum(size for _, _, size in self._entries())

    def evict(self) -> int:
        """Delete least recently used entries until the folder is under 80 % of its cap; returns how many went."""
        entries = list(self._entries())
        total = sum(size for _, _, size in entries)
        if total <= self.max_size_bytes:
            return 0
        removed = 0
        for path, _, size in sorted(entries, key=lambda e: e[1]):
            if total <= 0.8 * self.max_size_bytes:
                break
            try:
                path.unlink()
            except OSError:
                continue
            total -= size
            removed += 1
        return removed

    def _entries(self):
        if not self.folder.is_dir():
            return
        for path in self.folder.glob(f"*/*{SUFFIX}"):
            try:
                st = path.stat()
            except OSError:
                continue
            yield path, st.st_mtime_ns, st.st_size
