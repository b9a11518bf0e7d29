"""Simulated wall scans: a low-texture wall with QR codes, a crawler with a JACO2 arm and a D435.

    from posegraph_map.simulator import simulate
    summary = simulate("paper", Path("/tmp/sim-paper"), seed=0)

writes a session (``../shared/spec/session-format.md``) with ``truth/``. The pieces:
``config`` (pydantic ScenarioConfig), ``wall`` (geometry and the (u, v) parametrisation),
``texture`` (paint and QR codes), ``robot`` (arm errors, gravity sag, IK), ``plan``
(stations, codes, camera poses, joints), ``render`` (raycasting, colour, depth noise),
``runner`` (workers, files, truth).
"""

from posegraph_map.simulator.config import ScenarioConfig, list_scenarios, load_scenario
from posegraph_map.simulator.runner import SimulationSummary, simulate

__all__ = ["ScenarioConfig", "SimulationSummary", "list_scenarios", "load_scenario", "simulate"]
