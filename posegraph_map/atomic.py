"""Output folders written whole or not at all: a temporary folder beside OUT, renamed at the end.

Used by ``pipeline.run``, the simulator and the PCD importer. On any exception the temporary
folder (and any parent folder created for it) is removed and OUT is left as it was. A run
killed outright (SIGKILL, power loss) cannot clean up: the next ``atomic_folder`` for the same
OUT removes ``.OUT.tmp-PID`` and ``.OUT.old-PID`` folders whose process PID is gone.
"""

from __future__ import annotations

import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from posegraph_map.errors import InputError


@contextmanager
def atomic_folder(out: str | Path, replace: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder that becomes ``out`` when the block succeeds.

    An empty ``out`` is always replaced; one with content only when ``replace`` (the caller
    has checked that it may be); otherwise the commit refuses with an ``InputError``.
    """
    out = Path(out)
    created_parents = [p for p in reversed(out.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temporaries(out)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        _commit(tmp, out, replace)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for parent in reversed(created_parents):
            try:
                parent.rmdir()
            except OSError:
                break
        raise


def _commit(tmp: Path, out: Path, replace: bool) -> None:
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()
    if not out.exists():
        os.replace(tmp, out)
        return
    if not replace:
        raise InputError(out, "appeared while writing; refusing to overwrite it")
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def process_alive(pid: int) -> bool:
    """Whether a process with this PID exists (signal 0 only checks; another user's process counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_dead_temporaries(out: str | Path) -> list[Path]:
    """Remove ``.OUT.tmp-PID`` / ``.OUT.old-PID`` folders beside OUT left by processes that are gone; returns them."""
    out = Path(out)
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.(?:tmp|old)-(\d+)$")
    removed = []
    try:
        candidates = list(out.parent.iterdir())
    except OSError:
        return removed
    for p in candidates:
        m = pattern.match(p.name)
        if m and int(m.group(1)) != os.getpid() and p.is_dir() and not p.is_symlink() and not process_alive(int(m.group(1))):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed
