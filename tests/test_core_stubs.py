"""The type stubs ``_core.pyi`` describe exactly what the extension exports."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

from o2vmap import _core

STUB = Path(_core.__file__).with_name("_core.pyi")
if not STUB.exists():  # installed from a wheel next to the sources
    STUB = Path(__file__).resolve().parents[1] / "python" / "o2vmap" / "_core.pyi"


def _stub_names() -> tuple[set[str], set[str]]:
    tree = ast.parse(STUB.read_text())
    module = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "VoxelMap")
    methods = {n.name for n in cls.body if isinstance(n, ast.FunctionDef)}
    return module, methods


def test_every_export_has_a_stub_and_every_stub_exists() -> None:
    module, methods = _stub_names()
    exported = {
        n
        for n in dir(_core)
        if not n.startswith("_") and (inspect.isclass(getattr(_core, n)) or callable(getattr(_core, n)))
    }
    assert exported == module
    real = {n for n in dir(_core.VoxelMap) if not n.startswith("_")}
    assert real == methods - {"__init__"}


def test_every_method_has_a_docstring() -> None:
    for name in dir(_core.VoxelMap):
        if not name.startswith("_"):
            assert getattr(_core.VoxelMap, name).__doc__, f"VoxelMap.{name} has no docstring"
