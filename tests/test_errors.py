"""Every exception class of the package survives a pickle round trip (the process pool hands errors back that way)."""

from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import pytest

import posegraph_map
from posegraph_map.errors import InputError, PosegraphMapError, RotationError

# One example instance per exception class defined in the package. A new class without an
# entry here fails test_every_error_class_has_an_example, so none can escape the round trip.
EXAMPLES = {
    "posegraph_map.errors.PosegraphMapError": lambda: PosegraphMapError("something went wrong"),
    "posegraph_map.errors.InputError": lambda: InputError(Path("/s/captures.csv"), "'abc' is not a number", "line 4, column 'y'"),
    "posegraph_map.errors.RotationError": lambda: RotationError("determinant -1"),
    "posegraph_map.workers.WorkerFailed": lambda: _cls("posegraph_map.workers", "WorkerFailed")(
        "ValueError: a worker's exception that did not pickle"
    ),
    "posegraph_map.boards.graph.BoardCalibrationError": lambda: _cls("posegraph_map.boards.graph", "BoardCalibrationError")(
        "too few views"
    ),
}


def _cls(module: str, name: str) -> type:
    return getattr(importlib.import_module(module), name)


def package_exception_classes() -> dict[str, type]:
    found = {}
    for info in pkgutil.walk_packages(posegraph_map.__path__, prefix="posegraph_map."):
        module = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__ == module.__name__:
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_error_class_has_an_example():
    classes = package_exception_classes()
    assert "posegraph_map.errors.InputError" in classes  # the walk found the package's errors
    assert set(classes) == set(EXAMPLES)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_error_survives_pickling(name):
    err = EXAMPLES[name]()
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err)
    assert str(back) == str(err)
    assert back.args == err.args
    for attr in ("path", "problem", "where"):
        assert getattr(back, attr, None) == getattr(err, attr, None)


def test_input_error_message_is_one_line_and_names_file_and_row():
    err = InputError("/s/captures.csv", "'abc' is\nnot a number", "line 4")
    assert str(err) == "/s/captures.csv: line 4: 'abc' is not a number"
    assert str(InputError(None, "no file")) == "no file"


def _raise_input_error(k: int) -> None:
    raise InputError(Path(f"/s/color/{k:04d}.png"), "cannot be read as an image", f"capture {k}")


def test_input_error_crosses_a_process_pool_intact():
    # the reported bug: "TypeError: InputError.__init__() missing 1 required positional argument" in the parent
    with ProcessPoolExecutor(1, mp_context=get_context("fork")) as pool:
        with pytest.raises(InputError) as info:
            pool.submit(_raise_input_error, 3).result()
    assert str(info.value) == "/s/color/0003.png: capture 3: cannot be read as an image"
    assert info.value.path == Path("/s/color/0003.png") and info.value.where == "capture 3"
