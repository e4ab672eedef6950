"""The pure core imports numpy and the standard library only (DESIGN.md, API.md).

swarm/fov.py, every file of the swarm/control/ package, topology.py, sim.py, plan.py and
errors.py are parsed with ``ast`` (not imported, so a forbidden import cannot hide behind a
failing import). Allowed: ``__future__``, the standard library (``sys.stdlib_module_names``),
numpy, and these modules among themselves; imports under ``if TYPE_CHECKING:`` are for the
type checker only (never run) and are not counted. Also checked: no clocks (``time``), no
``logging``, no ``print`` — time comes in as an argument.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CORE = ("fov", "control", "topology", "sim", "plan", "errors")
CONTROL = ("__init__", "params", "law", "kernel", "reference", "controller")
CORE_FILES = tuple(
    sorted(
        {ROOT / "swarm" / "control" / f"{name}.py" for name in CONTROL}
        | set((ROOT / "swarm" / "control").glob("*.py"))
    )
    + [ROOT / "swarm" / f"{name}.py" for name in CORE if name != "control"]
)
CORE_IDS = [p.relative_to(ROOT).as_posix() for p in CORE_FILES]
FORBIDDEN_STDLIB = frozenset({"time", "logging"})


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the nodes in the body of an ``if TYPE_CHECKING:`` (never executed)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (
            (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
            or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")
        ):
            for stmt in node.body:
                skip.update(id(n) for n in ast.walk(stmt))
    return skip


def _imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, dotted module) for every import that runs, with ``from swarm import x`` as
    ``swarm.x``."""
    out: list[tuple[int, str]] = []
    skip = _type_checking_only(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside the swarm package
                base = "swarm" + (f".{node.module}" if node.module else "")
            else:
                base = node.module or ""
            if base == "swarm":
                out.extend((node.lineno, f"swarm.{alias.name}") for alias in node.names)
            else:
                out.append((node.lineno, base))
    return out


def impurities(source: str) -> list[str]:
    """Violations of the purity rule in one module's source, as readable strings."""
    tree = ast.parse(source)
    bad: list[str] = []
    for line, mod in _imported_modules(tree):
        top = mod.split(".")[0]
        if top in {"__future__", "numpy"}:
            continue
        if top == "swarm":
            parts = mod.split(".")
            if len(parts) >= 2 and parts[1] in CORE:
                continue
            bad.append(f"line {line}: imports {mod} (only swarm.{{{','.join(CORE)}}} allowed)")
            continue
        if top in FORBIDDEN_STDLIB:
            bad.append(f"line {line}: imports {mod} (no clocks or logging in the pure core)")
            continue
        if top not in sys.stdlib_module_names:
            bad.append(f"line {line}: imports {mod} (not numpy or the standard library)")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in {"print", "__import__"}
        ):
            bad.append(f"line {node.lineno}: calls {node.func.id}()")
    return bad


@pytest.mark.parametrize("path", CORE_FILES, ids=CORE_IDS)
def test_core_module_is_pure(path: Path) -> None:
    assert path.is_file(), f"{path.relative_to(ROOT)} is missing (the pure core must exist)"
    bad = impurities(path.read_text(encoding="utf-8"))
    assert not bad, f"{path.relative_to(ROOT)}:\n  " + "\n  ".join(bad)


def test_checker_flags_forbidden_imports() -> None:
    """The checker itself: it must catch what the rule forbids and pass what it allows."""
    ok = (
        "from __future__ import annotations\nimport math, itertools\nimport numpy as np\n"
        "from numpy.linalg import eigh\nfrom swarm import fov\nfrom swarm.control import x\n"
        "from . import topology\nfrom .sim import y\n"
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from swarm.config import S\n"
    )
    assert impurities(ok) == []
    for src, what in [
        ("import zenoh", "zenoh"),
        ("from swarm import config", "swarm.config"),
        ("if TYPE_CHECKING:\n    pass\nelse:\n    from swarm import config", "swarm.config"),
        ("if DEBUG:\n    from swarm.config import S", "swarm.config"),
        ("from swarm.bus import Bus", "swarm.bus"),
        ("from . import messages", "swarm.messages"),
        ("def f():\n    import msgspec\n", "msgspec"),
        ("import time", "time"),
        ("import logging.handlers", "logging"),
        ("import scipy.linalg", "scipy"),
        ("print('x')", "print"),
        ("m = __import__('zenoh')", "__import__"),
    ]:
        found = impurities(src)
        assert found and what in found[0], (src, found)
