"""A new session folder written whole or not at all (the importers' use of ``atomic.atomic_folder``)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from posegraph_map.atomic import atomic_folder
from posegraph_map.errors import InputError


@contextmanager
def new_session_folder(session_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder (with ``color/`` and ``depth/``) that becomes ``session_dir`` when the block succeeds.

    Refuses an existing ``session_dir``: an importer never overwrites what a user has.
    """
    session_dir = Path(session_dir)
    if session_dir.exists():
        raise InputError(session_dir, "already exists; refusing to overwrite (choose a new SESSION folder)")
    with atomic_folder(session_dir) as tmp:
        (tmp / "color").mkdir()
        (tmp / "depth").mkdir()
        yield tmp
