"""``posegraph-map simulate SCENARIO OUT``: write a simulated scan session with truth/."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Simulate a wall scan and write it as a session (with truth/) or as a PCD folder.

SCENARIO is a name under datasets/ (paper, large, faults, degenerate) or a path to a
scenario YAML (see posegraph_map/simulator/config.py for every field and its units).
The same seed gives the same bytes. OUT must not exist or be empty.

Examples:

  posegraph-map simulate paper /tmp/sim-paper

  posegraph-map simulate large /tmp/sim-large --scale 5      # 1000+ captures

  posegraph-map simulate faults /tmp/sim-faults --seed 3 --resolution 640x480

  posegraph-map simulate paper /tmp/paper-pcd --layout pcd   # then: posegraph-map import-pcd

  posegraph-map simulate paper /tmp/paper-ideal --ideal      # the old world, for tests of the machinery

By default the simulated arm and camera are "as built": every DH parameter, compliance,
backlash, drive and encoder errors, intrinsics, distortion, depth scale and colour-depth
registration differ from what session.yaml states (truth/arm_errors.yaml and
truth/sensor_errors.yaml list the planted values). --ideal plants only the parameters the
estimator models and a camera exactly as stated.
"""


def register(app: typer.Typer) -> None:
    @app.command("simulate", help=HELP)
    def simulate_command(
        scenario: str = typer.Argument(..., help="Scenario name under datasets/ or a path to a scenario YAML."),
        out: Path = typer.Argument(..., help="Output folder (must not exist or be empty)."),
        seed: int = typer.Option(0, "--seed", help="Random seed: same seed, same bytes."),
        scale: float = typer.Option(1.0, "--scale", help="Multiply the number of far and near captures."),
        layout: str = typer.Option("session", "--layout", help="'session' (the session format) or 'pcd' (organized PCDs + pose files)."),
        resolution: str = typer.Option(None, "--resolution", help="Colour resolution: 640x480, 1280x720 or 1920x1080 (default: the scenario's)."),
        workers: int = typer.Option(None, "--workers", help="Render processes (default: 2, or 1 for tiny scenarios)."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
        ideal: bool = typer.Option(False, "--ideal", help="The old ideal world: arm errors only in the estimator's own parameters, camera exactly as stated."),
    ) -> None:
        from rich.progress import Progress

        from posegraph_map.errors import InputError
        from posegraph_map.simulator import simulate

        if resolution is not None and resolution not in ("640x480", "1280x720", "1920x1080"):
            raise InputError(None, f"unknown resolution {resolution!r} (use 640x480, 1280x720 or 1920x1080)", "--resolution")
        with Progress(transient=True, disable=as_json) as bar:
            task = bar.add_task(f"simulating {scenario}", total=None)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            summary = simulate(scenario, out, seed=seed, scale=scale, layout=layout, resolution=resolution, workers=workers, progress=progress,
                               ideal=True if ideal else None)
        info = summary.as_dict()
        if as_json:
            typer.echo(json.dumps(info, indent=2))
            return
        typer.echo(
            f"{out}: {info['captures']} captures ({info['far_captures']} far, {info['near_captures']} near) at "
            f"{info['stations']} station(s), {info['codes']} QR codes, wall {info['wall_area_m2']} m^2, {info['elapsed_s']} s"
        )
        if info["hand_error_mm"]:
            typer.echo(
                f"reported-vs-true hand pose: median {info['hand_error_mm']['median']:.1f} mm / {info['hand_error_deg']['median']:.2f} deg, "
                f"max {info['hand_error_mm']['max']:.1f} mm / {info['hand_error_deg']['max']:.2f} deg"
            )
        if info["faults"]:
            typer.echo(f"planted faults (truth/faults.yaml): {', '.join(info['faults'])}")
