"""The layering rules, checked on the source: every ``import`` of every module (inside functions too) is read
with ``ast``, so a lazy import breaks a rule as much as one at the top of a file.

* No module under ``drivers/``, ``virdo/`` or ``protocols/`` imports a command module (``rig.cli``,
  ``rig.collect``, ``rig.demo``): the trainer and the devices do not depend on the recording command.
* The config and message layer imports no backend (nothing under ``drivers/``), no protocol, no trainer and
  no command module: a backend registers with the config (``rig.sim_catalogues`` entry point), not the
  other way round.
* No protocol imports a backend (``drivers/``, the simulator included): protocols reach devices over the
  bus only (``rig.client``), and the geometry they share with the simulator is in ``rig.geometry``.
* No two modules import each other, directly or through others (``rig.recorder`` <-> ``rig.recording`` was
  such a pair): the shared names of the recording live in ``rig.contract``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rig", "drivers", "protocols", "virdo")
COMMAND_MODULES = frozenset({"rig.cli", "rig.collect", "rig.demo"})
CONFIG_AND_MESSAGE_LAYER = frozenset(
    {
        "rig.bus",
        "rig.cdr",
        "rig.config",
        "rig.contract",
        "rig.errors",
        "rig.geometry",
        "rig.messages",
        "rig.tls",
        "rig.zenoh_security",
    }
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, name: str, is_package: bool = False) -> set[str]:
    """Every module ``source`` (the module ``name``) imports, anywhere in it: ``import a.b`` gives ``a.b``,
    ``from a import b`` gives ``a`` and ``a.b`` (``b`` may be a module), relative imports resolved."""
    out: set[str] = set()
    package = name.split(".") if is_package else name.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{alias.name}" for alias in node.names)
    return out


def project_imports() -> dict[str, set[str]]:
    """Module -> the project modules it imports (names that are not project modules are dropped)."""
    files = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        found = imported_modules(path.read_text(), name, path.name == "__init__.py")
        graph[name] = {m for m in found if m in files and m != name}
    return graph


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_the_checker_sees_lazy_and_relative_imports() -> None:
    src = "import os\ndef f():\n    from rig.collect import collect\n    from . import sibling\n"
    found = imported_modules(src, "virdo.thing")
    assert {"os", "rig.collect", "rig.collect.collect", "virdo", "virdo.sibling"} <= found
    graph = project_imports()
    assert "rig.contract" in graph["rig.recorder"] and "rig.recorder" in graph["rig.recording"]


def test_no_driver_trainer_or_protocol_imports_a_command_module() -> None:
    bad = [
        f"{mod} imports {imp}"
        for mod, imps in project_imports().items()
        if any(_under(mod, p) for p in ("drivers", "virdo", "protocols"))
        for imp in sorted(imps & COMMAND_MODULES)
    ]
    assert not bad, "modules below the commands import a command module:\n" + "\n".join(bad)


def test_the_config_and_message_layer_imports_no_backend() -> None:
    graph = project_imports()
    missing = CONFIG_AND_MESSAGE_LAYER - graph.keys()
    assert not missing, f"the layer names modules that do not exist: {sorted(missing)}"
    bad = [
        f"{mod} imports {imp}"
        for mod in sorted(CONFIG_AND_MESSAGE_LAYER)
        for imp in sorted(graph[mod])
        if imp in COMMAND_MODULES or any(_under(imp, p) for p in ("drivers", "protocols", "virdo"))
    ]
    assert not bad, "the config and message layer depends on a layer above it:\n" + "\n".join(bad)


def test_no_protocol_imports_a_backend() -> None:
    bad = [
        f"{mod} imports {imp}"
        for mod, imps in project_imports().items()
        if _under(mod, "protocols")
        for imp in sorted(imps)
        if _under(imp, "drivers")
    ]
    assert not bad, "protocols must reach devices over the bus only:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_no_two_modules_import_each_other() -> None:
    graph = project_imports()
    assert "rig.recording" not in graph["rig.recorder"], "the writer must not import the reader"
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)
