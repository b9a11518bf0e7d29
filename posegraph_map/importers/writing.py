"""Write a new session folder whole or not at all (shared by the importers)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from posegraph_map.atomic import atomic_folder
from posegraph_map.errors import InputError


@contextmanager
def new_session_folder(session_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder (with color/ and depth/) that becomes ``session_dir`` when the block succeeds.

    Refuses an existing ``session_dir``; on any error removes the temporary folder and any parent
    folders it created (``atomic.atomic_folder``), so nothing half-written is left.
    """
    session_dir = Path(session_dir)
    if session_dir.exists():
        raise InputError(session_dir, "already exists; refusing to overwrite (choose a new SESSION folder)")
    with atomic_folder(session_dir) as tmp:
        (tmp / "color").mkdir()
        (tmp / "depth").mkdir()
        yield tmp
