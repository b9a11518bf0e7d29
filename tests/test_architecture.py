"""The shape of the code: ``refine`` stays a short table of contents, benchmark code stays out of
the package, and the benchmarks call posegraph-map's public API only. Each check is shown to fail
on a planted example.
"""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

from posegraph_map import pipeline

REPO = Path(__file__).resolve().parents[1]
REFINE_MAX_LINES = 60


def too_long(source: str, max_lines: int = REFINE_MAX_LINES) -> bool:
    """A function's source (signature and docstring included) longer than ``max_lines``."""
    return len(source.splitlines()) > max_lines


def test_refine_is_at_most_60_lines():
    source = inspect.getsource(pipeline.refine)
    assert source.startswith("def refine(")
    assert not too_long(source), f"refine is {len(source.splitlines())} lines"


def test_the_length_check_fails_on_a_61_line_function():
    planted = "def refine(session):\n" + "    session = session\n" * 59 + "    return session\n"
    assert len(planted.splitlines()) == 61 and too_long(planted)
    assert not too_long("\n".join(planted.splitlines()[:60]))


# --------------------------------------------------------------------------- benchmark code out of the package


def test_the_baselines_live_in_benchmarks_not_in_the_package():
    assert not (REPO / "posegraph_map" / "baselines").exists()
    assert (REPO / "benchmarks" / "opencv_handeye.py").is_file() and (REPO / "benchmarks" / "multiway.py").is_file()
    # only `posegraph-map bench` (commands/bench.py) runs the benchmark package, from a source checkout
    package = sorted(p for p in (REPO / "posegraph_map").rglob("*.py") if p != REPO / "posegraph_map" / "commands" / "bench.py")
    assert [v for p in package for v in _imports_of(p.read_text(), "benchmarks")] == []


def test_the_import_check_sees_both_import_forms():
    planted = "import benchmarks.cli\nfrom benchmarks.harness import run_benchmark\nimport numpy\n"
    assert _imports_of(planted, "benchmarks") == ["benchmarks.cli", "benchmarks.harness"]


def _imports_of(source: str, top: str) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.split(".")[0] == top]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == top:
            found.append(node.module)
    return found


# --------------------------------------------------------------------------- benchmarks use the public API


def private_api_uses(source: str, filename: str = "<planted>") -> list[str]:
    """Private names imported from posegraph_map, posegraph_map objects patched, ``inspect.signature`` probing."""
    tree = ast.parse(source, filename)
    ours: set[str] = set()  # names bound to posegraph_map modules or objects
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            ours |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name.startswith("posegraph_map")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("posegraph_map"):
            for a in node.names:
                ours.add(a.asname or a.name)
                if a.name.startswith("_"):
                    found.append(f"{filename}:{node.lineno}: imports the private {node.module}.{a.name}")

    def root(n):
        while isinstance(n, ast.Attribute):
            n = n.value
        return n.id if isinstance(n, ast.Name) else None

    for node in ast.walk(tree):
        if isinstance(node, ast.Assign | ast.AugAssign):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                if isinstance(t, ast.Attribute) and root(t) in ours:
                    found.append(f"{filename}:{node.lineno}: patches {ast.unparse(t)}")
        elif isinstance(node, ast.Call):
            name = ast.unparse(node.func)
            if name in ("setattr", "monkeypatch.setattr") and node.args and root(node.args[0]) in ours:
                found.append(f"{filename}:{node.lineno}: patches {ast.unparse(node.args[0])}")
            if name in ("inspect.signature", "signature"):
                found.append(f"{filename}:{node.lineno}: probes a signature")
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__") and root(node) in ours:
            found.append(f"{filename}:{node.lineno}: uses the private {ast.unparse(node)}")
    return found


# Known exceptions, each with its reason (to be replaced by a public option, then removed from here):
KNOWN_PATCHES = {
    "arm_calibration_bench.py": "--before swaps arm_model.identification_jacobian and variance.LU_SOLVE_REDUNDANCY "
                                "to time the earlier implementation",
}


def test_benchmarks_call_the_public_api_only():
    found = [v for p in sorted((REPO / "benchmarks").glob("*.py")) if p.name not in KNOWN_PATCHES
             for v in private_api_uses(p.read_text(), p.name)]
    assert found == []


def test_the_known_exceptions_are_still_needed():
    """An entry of KNOWN_PATCHES whose file no longer patches anything must be removed."""
    for name in KNOWN_PATCHES:
        path = REPO / "benchmarks" / name
        assert path.is_file() and private_api_uses(path.read_text(), name), name


PLANTED_BENCHMARK = '''
import inspect
import posegraph_map.pipeline as pl
from posegraph_map.stages.front_end import _helper

def run(front):
    pl.run_front_end = lambda *a: front
    if "front_end" in inspect.signature(pl.refine).parameters:
        pass
    return pl._with_landmarks
'''


def test_the_public_api_check_fails_on_a_planted_benchmark():
    found = private_api_uses(PLANTED_BENCHMARK)
    assert len(found) == 4, found
    assert any("private posegraph_map.stages.front_end._helper" in f for f in found)
    assert any("patches pl.run_front_end" in f for f in found)
    assert any("probes a signature" in f for f in found)
    assert any("private pl._with_landmarks" in f for f in found)
