"""Simulated sessions for the benchmark, cached by (scenario, overrides, seed, scale).

A session is simulated into ``CACHE/<key>/`` once; a ``.complete`` marker written last
tells a finished session from one interrupted half way.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

log = logging.getLogger(__name__)

MARKER = ".complete"


def session_key(scenario: str, seed: int, scale: float, overrides: dict | None) -> str:
    extra = json.dumps(overrides or {}, sort_keys=True)
    digest = hashlib.sha1(extra.encode()).hexdigest()[:8] if overrides else "base"
    return f"{Path(scenario).stem}-s{seed}-x{scale:g}-{digest}"


def ensure_session(
    scenario: str, cache: Path, seed: int = 0, scale: float = 1.0, overrides: dict | None = None
) -> Path:
    """The session folder of this simulation, simulating it first when the cache lacks it.

    ``scenario`` is a shipped scenario name (``paper``) or a YAML path; ``overrides`` are
    dotted ScenarioConfig fields, e.g. ``{"imaging.resolution": "640x480"}``.
    """
    from posegraph_map.simulator import simulate
    from posegraph_map.simulator.config import load_scenario

    cache = Path(cache)
    folder = cache / session_key(scenario, seed, scale, overrides)
    _wait_for_other_writer(folder)
    # the simulator renames a finished session into place, so a folder with session.yaml is whole
    if (folder / MARKER).is_file() or (folder / "session.yaml").is_file():
        (folder / MARKER).write_text("ok\n")
        return folder
    if folder.exists():
        shutil.rmtree(folder)
    cache.mkdir(parents=True, exist_ok=True)
    config = load_scenario(scenario)
    if overrides:
        config = config.with_overrides(**overrides)
    log.info("simulating %s (seed %d, scale %g) into %s", scenario, seed, scale, folder)
    simulate(config, folder, seed=seed, scale=scale)
    (folder / MARKER).write_text("ok\n")
    return folder


def _wait_for_other_writer(folder: Path, poll_s: float = 10.0) -> None:
    """Wait while another live process is simulating into ``folder`` (its ``.NAME.partial-PID``)."""
    while True:
        alive = []
        for partial in folder.parent.glob(f".{folder.name}.partial-*"):
            try:
                pid = int(partial.name.rsplit("-", 1)[1])
                os.kill(pid, 0)
                alive.append(pid)
            except (ValueError, ProcessLookupError):
                continue
            except PermissionError:
                alive.append(-1)
        if not alive:
            return
        log.info("waiting for process %s to finish simulating %s", alive, folder)
        time.sleep(poll_s)


def capture_count(session_dir: Path) -> int:
    with open(Path(session_dir) / "captures.csv", encoding="utf-8") as f:
        return max(0, sum(1 for line in f if line.strip()) - 1)
