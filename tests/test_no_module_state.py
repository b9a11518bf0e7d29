"""No module-level mutable state in the package: no ``global`` statement, no module-level
container or object that a function changes, no module-level memo cache beyond the two listed.

Worker state lives in worker objects (``workers.WorkerPool`` keeps the object its initializer
built in each process; ``FrontEndWorker``, ``RenderWorker``), not in module globals. The scan
reads every module's source (ast, nothing imported) and is shown to fail on planted examples.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "posegraph_map"

MUTATING_METHODS = {"append", "extend", "insert", "update", "setdefault", "pop", "popitem", "clear", "add", "remove",
                    "discard", "appendleft", "extendleft", "__setitem__", "__delitem__"}
CACHE_DECORATORS = {"cache", "lru_cache", "functools.cache", "functools.lru_cache"}
# Module-level memo caches kept on purpose (each is a pure function of what never changes in a run):
CACHES_ALLOWED = {
    "front_end_cache.py:code_version": "a hash of the installed source files and library versions, memoised",
    "executors.py:_ray_function": "a Ray worker's map function by its object reference (immutable in Ray's store), resolved once",
}


def _module_names(tree: ast.Module) -> set[str]:
    """Names bound by module-level assignments (not functions, classes or imports)."""
    names = set()
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign | ast.AugAssign) else []
        for t in targets:
            for n in ast.walk(t):
                if isinstance(n, ast.Name):
                    names.add(n.id)
    return names


def _root_name(node: ast.AST) -> str | None:
    """``x`` of ``x``, ``x[k]``, ``x.a``, ``x[k].a[j]``."""
    while isinstance(node, ast.Subscript | ast.Attribute):
        node = node.value
    return node.id if isinstance(node, ast.Name) else None


def _locals(fn: ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda) -> set[str]:
    """Names a function binds itself (arguments, assignments, loops, with, comprehensions): they shadow module names."""
    args = fn.args
    out = {a.arg for a in args.posonlyargs + args.args + args.kwonlyargs}
    out |= {a.arg for a in (args.vararg, args.kwarg) if a is not None}
    for n in ast.walk(fn):
        if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            out.add(n.id)
    return out


def state_violations(source: str, filename: str = "<planted>") -> list[str]:
    """Every ``global`` statement, and every change a function makes to a module-level name's contents."""
    tree = ast.parse(source, filename)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Global):
            found.append(f"{filename}:{node.lineno}: global {', '.join(node.names)}")
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for d in node.decorator_list:
                if ast.unparse(d.func if isinstance(d, ast.Call) else d) in CACHE_DECORATORS and f"{filename}:{node.name}" not in CACHES_ALLOWED:
                    found.append(f"{filename}:{node.lineno}: {node.name} caches its results in the module")
    module = _module_names(tree)
    functions = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)]
    for fn in functions:
        shadowed = _locals(fn)
        for n in ast.walk(fn):
            changed = []
            if isinstance(n, ast.Assign | ast.AugAssign | ast.AnnAssign | ast.Delete):
                targets = n.targets if isinstance(n, ast.Assign | ast.Delete) else [n.target]
                changed = [t for t in targets if isinstance(t, ast.Subscript | ast.Attribute)]
            elif isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in MUTATING_METHODS:
                changed = [n.func.value]
            for t in changed:
                name = _root_name(t)
                if name in module and name not in shadowed:
                    found.append(f"{filename}:{n.lineno}: a function changes the module-level {name!r}")
    return found


def _package_sources() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_the_scan_sees_the_whole_package():
    sources = _package_sources()
    assert len(sources) > 50
    assert PACKAGE / "executors.py" in sources and PACKAGE / "clouds" / "registration.py" in sources


@pytest.mark.parametrize("path", _package_sources(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_level_mutable_state(path):
    assert state_violations(path.read_text(), str(path.relative_to(PACKAGE))) == []


# --------------------------------------------------------------------------- the scan can fail

PLANTED_GLOBAL = '''
_RENDERER = None

def init(payload):
    global _RENDERER
    _RENDERER = payload
'''

PLANTED_DICT = '''
_WORKER_STATE: dict = {}

def init(clouds):
    _WORKER_STATE["clouds"] = clouds
'''

PLANTED_METHOD = '''
_SEEN = []

class Worker:
    def __call__(self, item):
        _SEEN.append(item)
        return item
'''

PLANTED_CACHE = '''
import functools

@functools.lru_cache(maxsize=None)
def load_model(name):
    return [name]
'''

PLANTED_ATTRIBUTE = '''
class Options:
    verbose = False

_OPTIONS = Options()

def configure():
    _OPTIONS.verbose = True
'''

CLEAN = '''
UNITS = {"m": 1.0, "mm": 1e-3}
_CHUNK = 8

def scale(values, unit):
    out = {}
    out["scaled"] = [v * UNITS[unit] for v in values]
    seen = []
    seen.append(_CHUNK)
    return out

def shadow(UNITS):
    UNITS["km"] = 1e3  # an argument that happens to share the name
'''


@pytest.mark.parametrize("source, what", [
    (PLANTED_GLOBAL, "global _RENDERER"),
    (PLANTED_DICT, "'_WORKER_STATE'"),
    (PLANTED_METHOD, "'_SEEN'"),
    (PLANTED_ATTRIBUTE, "'_OPTIONS'"),
    (PLANTED_CACHE, "load_model caches"),
])
def test_the_scan_fails_on_planted_module_state(source, what):
    found = state_violations(source)
    assert len(found) == 1 and what in found[0], found


def test_the_scan_passes_module_constants_and_local_containers():
    assert state_violations(CLEAN) == []
