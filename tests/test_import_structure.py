"""The layers of the package, checked by walking every module's imports (issue 17).

Layers, lowest first: ``teleop.common`` base modules (errors, validate), the wire
format and the scenario config, the controllers, analysis and simulated plants; the
channel; the shared station machinery; the runtime that composes channel and
stations; the station packages; the applications. A module may import its own
package and lower layers only; there is no cycle among the packages; nothing under
the shared runtime imports ``teleop.master`` or ``teleop.slave``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: folder -> import name, as in pyproject's package-dir
PACKAGE_DIRS = {"apps": "teleop", "master": "teleop.master", "slave": "teleop.slave",
                "channel": "teleop.channel", "common": "teleop.common"}


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for folder, name in PACKAGE_DIRS.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            parts = [name, *rel]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(module: str, path: Path) -> set[str]:
    """Every teleop module ``module`` imports (static, anywhere in the file)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                prefix = base[: len(base) - node.level + 1]
                target = ".".join(prefix + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            for a in node.names:  # ``from teleop.x import y`` where y is a module
                if f"{target}.{a.name}" in MODULES:
                    found.add(f"{target}.{a.name}")
    return {m for m in found if m == "teleop" or m.startswith("teleop.")}


def package_of(module: str) -> str:
    """The package a module belongs to, at the granularity of the layers."""
    parts = module.split(".")
    if parts[:2] == ["teleop", "common"]:
        if len(parts) >= 3 and f"teleop.common.{parts[2]}" in MODULES and \
                MODULES[f"teleop.common.{parts[2]}"].name == "__init__.py":
            return ".".join(parts[:3])
        return "teleop.common"  # base modules: errors, validate
    if parts[:2] in (["teleop", "channel"], ["teleop", "master"], ["teleop", "slave"]):
        return ".".join(parts[:2])
    return "teleop"  # the applications


#: package -> layer; a package may import packages of its own or a lower layer only
LAYERS = {
    "teleop.common": 0,
    "teleop.common.wire": 1, "teleop.common.scenario": 1,
    "teleop.common.control": 2, "teleop.common.analysis": 2, "teleop.common.sim": 3,
    "teleop.common.vision": 2, "teleop.common.intent": 2,
    "teleop.channel": 4,
    "teleop.common.stations": 5,
    "teleop.common.runtime": 6,
    "teleop.master": 7, "teleop.slave": 7,
    "teleop": 8,
}


def _edges() -> dict[tuple[str, str], list[str]]:
    edges: dict[tuple[str, str], list[str]] = {}
    for module, path in MODULES.items():
        src = package_of(module)
        for target in _imports(module, path):
            dst = package_of(target)
            if dst != src:
                edges.setdefault((src, dst), []).append(f"{module} -> {target}")
    return edges


def test_every_package_has_a_layer() -> None:
    packages = {package_of(m) for m in MODULES}
    assert packages - set(LAYERS) == set(), "add new packages to LAYERS (and the architecture doc)"


def test_imports_only_go_down_the_layers() -> None:
    bad = [f"{why}  ({src} at layer {LAYERS[src]} imports {dst} at layer {LAYERS[dst]})"
           for (src, dst), whys in _edges().items() for why in whys
           if LAYERS.get(dst, 99) > LAYERS.get(src, -1)]
    assert bad == [], "\n".join(bad)


def test_no_cycle_among_packages() -> None:
    graph: dict[str, set[str]] = {}
    for src, dst in _edges():
        graph.setdefault(src, set()).add(dst)
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                pytest.fail("import cycle: " + " -> ".join(path[path.index(m):] + [m]))
            if m not in state:
                visit(m)
        path.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_shared_runtime_never_imports_the_stations() -> None:
    bad = [f"{m} -> {t}" for m, p in MODULES.items() if m.startswith("teleop.common")
           for t in _imports(m, p) if t.startswith(("teleop.master", "teleop.slave"))]
    assert bad == [], "\n".join(bad)


def test_the_walk_sees_imports() -> None:
    """The checker itself: a known edge is found (so an empty result means something)."""
    assert "teleop.channel.delay" in _imports("teleop.common.runtime.node", MODULES["teleop.common.runtime.node"])
    assert ("teleop.common.runtime", "teleop.channel") in _edges()
