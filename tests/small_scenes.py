"""A simulator scenario cut down for tests: codes >= 40 mm, a few far captures a station, 640x480."""

from __future__ import annotations

from pathlib import Path

import yaml


def write_small_scenario(path: Path, name: str, far_per_station: int, base: str = "paper", **faults) -> Path:
    """Write ``base``'s scenario as ``name`` with only its codes >= 40 mm, ``far_per_station`` far captures a
    station and 640x480 images (``faults`` merged into its faults) to ``path``; returns ``path``."""
    from posegraph_map.simulator.config import load_scenario

    data = load_scenario(base).model_dump(mode="json")
    data["name"] = name
    data["codes"] = [c for c in data["codes"] if c["size_mm"] >= 40]
    data["captures"]["far_per_station"] = far_per_station
    data["imaging"]["resolution"] = "640x480"
    if faults:
        data["faults"] = {**data.get("faults", {}), **faults}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path
