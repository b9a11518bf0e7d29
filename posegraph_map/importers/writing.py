"""Write a new session folder whole or not at all (shared by the importers)."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from posegraph_map.errors import InputError


@contextmanager
def new_session_folder(session_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``session_dir``; rename it into place when the block succeeds.

    Refuses an existing ``session_dir``; on any error removes the temporary folder and any parent
    folders it created, so nothing half-written is left.
    """
    session_dir = Path(session_dir)
    if session_dir.exists():
        raise InputError(session_dir, "already exists; refusing to overwrite (choose a new SESSION folder)")
    created_parents = [p for p in reversed(session_dir.parents) if not p.exists()]
    tmp = session_dir.parent / f".{session_dir.name}.importing-{os.getpid()}"
    try:
        (tmp / "color").mkdir(parents=True)
        (tmp / "depth").mkdir()
        yield tmp
        if session_dir.exists():
            raise InputError(session_dir, "appeared while importing; refusing to overwrite")
        os.rename(tmp, session_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for parent in reversed(created_parents):
            try:
                parent.rmdir()
            except OSError:
                break
        raise
