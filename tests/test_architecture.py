"""The package's layers: every import runs down (or sideways within one subpackage), and none runs in a circle.

Layers, lowest first (see the README's "Architecture")::

    errors  ->  io  ->  model.codegen  ->  model  ->  estimation | vision | ultrasound  ->  control | sim
    ->  experiments
    ->  plotting  ->  cli (and the package's lazy public API)

``estimation``, ``vision`` and ``ultrasound`` share a layer: the image tracker and the volume tracker take the
estimator's prediction as arrays.

``control`` and ``sim`` share a layer and may not import each other: a
controller never sees the simulated world, only the model.  Function-level
(lazy) imports may run up in two places only: a result of ``experiments``
drawing itself with ``plotting`` (``.plot()``, ``.save()``), and the package's
lazy public API in ``__init__``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mpc_needle"

LAYERS = {"errors": 0, "io": 1, "model.codegen": 2, "model": 3, "estimation": 4, "vision": 4, "ultrasound": 4,
          "control": 5, "sim": 5,
          "experiments": 6, "plotting": 7, "cli": 8, "__init__": 8, "__main__": 9}
LAZY_UP = {("experiments", "plotting")}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _role(module: str) -> str:
    """The layer key of a module: its longest prefix in LAYERS."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in LAYERS:
            return key
    raise KeyError(module)


def _imports(module: str, path: Path) -> list[tuple[str, bool]]:
    """(imported module of the package, at module level?) for every import of ``module``."""
    tree = ast.parse(path.read_text())
    package = list(path.relative_to(PACKAGE).parent.parts)  # the package the module is in
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)]
            target = ".".join([*base, *(node.module.split(".") if node.module else [])])
            names = [target] if node.module else [f"{target}.{a.name}".lstrip(".") for a in node.names]
            found += [(n.lstrip("."), id(node) in top_level) for n in names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("mpc_needle"):
            found.append((node.module.removeprefix("mpc_needle").lstrip("."), id(node) in top_level))
    return found


MODULES = _modules()


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m))
def test_imports_run_down_the_layers(module):
    role = _role(module)
    for target, top in _imports(module, MODULES[module]):
        if target not in MODULES:
            target = target.rsplit(".", 1)[0]  # "from .x import name"
        assert target in MODULES, f"{module} imports {target}, which is not a module of the package"
        other = _role(target)
        if other == role or other.startswith(role + ".") or role.startswith(other + "."):
            continue  # within one subpackage
        up = LAYERS[other] > LAYERS[role]
        sideways = LAYERS[other] == LAYERS[role]
        if top:
            assert not up and not sideways, f"{module} ({role}) imports {target} ({other}) at module level"
        else:
            allowed = role in ("__init__", "cli") or (role.split(".")[0], other.split(".")[0]) in LAZY_UP
            assert allowed or not (up or sideways), f"{module} ({role}) lazily imports {target} ({other})"


def test_no_import_cycles():
    graph = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for target, top in _imports(m, path):
            target = target if target in MODULES else target.rsplit(".", 1)[0]
            if top and target != m and target in MODULES and not m.startswith(target + ".") and target:
                graph[m].add(target)
    state: dict = {}

    def visit(m, stack):
        state[m] = "open"
        for n in graph[m]:
            assert state.get(n) != "open", "import cycle: " + " -> ".join([*stack, m, n])
            if n not in state:
                visit(n, [*stack, m])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])
