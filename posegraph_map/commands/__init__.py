"""CLI commands: each module here defines ``register(app: typer.Typer)``.

``posegraph_map.cli`` discovers them with pkgutil, so adding a command is adding a module.
Keep heavy imports (open3d, gtsam, rerun) inside the command bodies so ``--help`` is fast.
"""
