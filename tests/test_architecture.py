"""The import contract between the packages, checked on every ``make test``.

Theory of operation
-------------------
Every module of the four packages is parsed (never imported) and every ``import`` statement in
it is collected: module level and inside functions, ``if TYPE_CHECKING`` blocks included (a
type-only import is still knowledge of that module), relative imports resolved against the
module's package, ``from pkg import name`` resolved to the submodule ``pkg.name`` when there is
one, and ``importlib.import_module("literal")``. On that graph the layering rules below are
plain predicates; the pure-module rule follows the graph transitively (importing a module runs
its parent packages' ``__init__`` too), so a pure module cannot reach Zenoh through a helper.

The checker is a function of module texts, so ``test_checker_catches_*`` feed it synthetic
modules that break each rule: the contract test cannot pass by not looking.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("wsn_common", "ccd_server", "sensor_nodes", "robot_client")
PROCESS_PACKAGES = ("ccd_server", "sensor_nodes", "robot_client")

#: Pure modules: no Zenoh, no asyncio, no transport, no service shell, no CLI.
PURE_PREFIXES = ("wsn_common", "ccd_server.mapping", "ccd_server.planning", "ccd_server.fleet")
PURE_MODULES = ("sensor_nodes.sonar", "sensor_nodes.routing", "robot_client.kinematics",
                "robot_client.follower", "robot_client.local_nav", "robot_client.keep_clear",
                "sensor_nodes.robots", "ccd_server.tools.fleet_sim", "ccd_server.viewer.state",
                "ccd_server.viewer.keyclass", "ccd_server.viewer.web_raster", "ccd_server.viewer.web_scene",
                "ccd_server.viewer.web_actions", "sensor_nodes.crosstalk", "sensor_nodes.firing_schedule",
                "sensor_nodes.radio_link", "ccd_server.tools.experiment2", "ccd_server.tools.experiment2_layouts",
                "ccd_server.tools.experiment2_stats")
IMPURE_PREFIXES = ("wsn_common.io",)
FORBIDDEN_IN_PURE = ("zenoh", "asyncio", "wsn_common.io", "ccd_server.service")
CCD_SUBPACKAGES = ("mapping", "planning", "fleet", "service", "tools")


@dataclass(frozen=True)
class ModuleSource:
    """One module's text and whether it is a package ``__init__`` (relative imports need it)."""

    text: str
    is_package: bool = False


def under(name: str, prefix: str) -> bool:
    """``name`` is ``prefix`` or a module inside it."""
    return name == prefix or name.startswith(prefix + ".")


def under_any(name: str, prefixes: Iterable[str]) -> bool:
    return any(under(name, p) for p in prefixes)


def is_pure(name: str) -> bool:
    return (under_any(name, PURE_PREFIXES) and not under_any(name, IMPURE_PREFIXES)) \
        or name in PURE_MODULES


def is_cli(name: str) -> bool:
    """A project CLI module (``ccd_server.cli``, ``wsn_common.io.cli``, ...)."""
    return name.split(".")[0] in PACKAGES and name.rsplit(".", 1)[-1].endswith("cli")


def discover(root: Path = ROOT) -> dict[str, ModuleSource]:
    """Every module of the four packages under ``root``, by dotted name."""
    modules: dict[str, ModuleSource] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts.pop()
            modules[".".join(parts)] = ModuleSource(path.read_text(encoding="utf-8"), is_package)
    return modules


def imports_of(name: str, source: ModuleSource, known: Iterable[str]) -> set[str]:
    """Dotted names of everything ``name`` imports, relative imports resolved."""
    known = set(known)
    package = name if source.is_package else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source.text, filename=name)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                if node.level - 1 > len(base):
                    raise ImportError(f"{name}: relative import beyond the top package")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in known else target)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            found.add(node.args[0].value)
    found.discard("")
    return found


def import_graph(modules: Mapping[str, ModuleSource]) -> dict[str, set[str]]:
    return {name: imports_of(name, src, modules) for name, src in modules.items()}


def project_top(name: str) -> str | None:
    top = name.split(".")[0]
    return top if top in PACKAGES else None


# ---- the rules: each returns readable violations, empty when the contract holds ----------------
def shared_package_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """wsn_common imports none of the three process packages."""
    return [f"{m} imports {t}" for m, targets in sorted(graph.items()) if under(m, "wsn_common")
            for t in sorted(targets) if project_top(t) in PROCESS_PACKAGES]


def edge_package_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """sensor_nodes and robot_client import only wsn_common and their own package."""
    out = []
    for m, targets in sorted(graph.items()):
        own = m.split(".")[0]
        if own not in ("sensor_nodes", "robot_client"):
            continue
        out += [f"{m} imports {t}" for t in sorted(targets)
                if project_top(t) not in (None, "wsn_common", own)]
    return out


def ccd_server_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """ccd_server reaches sensor_nodes / robot_client only from ccd_server.tools."""
    return [f"{m} imports {t}" for m, targets in sorted(graph.items())
            if under(m, "ccd_server") and not under(m, "ccd_server.tools")
            for t in sorted(targets) if project_top(t) in ("sensor_nodes", "robot_client")]


def _forbidden_for_pure(target: str) -> bool:
    return under_any(target, FORBIDDEN_IN_PURE) or is_cli(target)


def pure_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """No pure module reaches zenoh, asyncio, wsn_common.io, ccd_server.service or a CLI, directly
    or through the project modules (and their parent packages) it imports."""
    out = []
    for start in sorted(m for m in graph if is_pure(m)):
        chain_to = {start: [start]}
        todo = [start]

        def reach(frm: str, target: str) -> None:
            parts = target.split(".")
            for k in range(1, len(parts) + 1):  # importing a.b.c runs a and a.b first
                step = ".".join(parts[:k])
                if step in graph and step not in chain_to:
                    chain_to[step] = chain_to[frm] + [step]
                    todo.append(step)

        reach(start, start)  # the start's own parent packages run before it
        while todo:
            m = todo.pop()
            for t in sorted(graph.get(m, ())):
                if _forbidden_for_pure(t):
                    out.append(" -> ".join(chain_to[m] + [t]))
                elif project_top(t) is not None:
                    reach(m, t)
    return sorted(set(out))


def unit_of(name: str) -> str:
    """The sub-package a module belongs to for the cycle rule: ``ccd_server.<sub>``,
    ``wsn_common.io`` apart from the rest of ``wsn_common``, whole ``sensor_nodes`` /
    ``robot_client``; ``ccd_server``'s own top-level modules (``cli``) are ``ccd_server``."""
    parts = name.split(".")
    if parts[0] == "ccd_server" and len(parts) > 1 and parts[1] in CCD_SUBPACKAGES:
        return ".".join(parts[:2])
    if parts[0] == "wsn_common" and len(parts) > 1 and parts[1] == "io":
        return "wsn_common.io"
    return parts[0]


def cycle_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """Strongly connected groups of sub-packages (Tarjan), each with one edge that closes it."""
    units: dict[str, dict[str, tuple[str, str]]] = {}
    for m, targets in graph.items():
        u = unit_of(m)
        units.setdefault(u, {})
        for t in targets:
            if project_top(t) is None:
                continue
            v = unit_of(t)
            if v != u:
                units[u].setdefault(v, (m, t))
                units.setdefault(v, {})
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(u: str) -> None:
        index[u] = low[u] = len(index)
        stack.append(u)
        on_stack.add(u)
        for v in units[u]:
            if v not in index:
                visit(v)
                low[u] = min(low[u], low[v])
            elif v in on_stack:
                low[u] = min(low[u], index[v])
        if low[u] == index[u]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == u:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for u in sorted(units):
        if u not in index:
            visit(u)
    out = []
    for group in sorted(groups):
        edges = [f"{m} imports {t}" for u in group for v, (m, t) in sorted(units[u].items())
                 if v in group]
        out.append(f"cycle between {' <-> '.join(group)}: " + "; ".join(edges))
    return out


RULES = {
    "wsn_common imports no process package": shared_package_violations,
    "sensor_nodes / robot_client import only wsn_common and themselves": edge_package_violations,
    "ccd_server imports nodes / robot only from ccd_server.tools": ccd_server_violations,
    "pure modules reach no zenoh, asyncio, io, service or cli": pure_violations,
    "no import cycles between sub-packages": cycle_violations,
}


# ---- the contract on the real tree -----------------------------------------------------------------
@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(discover())


def test_the_walker_sees_the_tree(graph):
    # a checker that found no modules or no edges would pass every rule below
    assert {"wsn_common.protocol", "ccd_server.mapping.fuzzy_map", "sensor_nodes.sonar",
            "robot_client.follower", "wsn_common.io.zenoh_bus"} <= set(graph)
    assert "ccd_server.mapping.cones" in graph["ccd_server.mapping.fuzzy_map"]
    assert "zenoh" in graph["wsn_common.io.zenoh_bus"]
    assert sum(is_pure(m) for m in graph) >= 25


@pytest.mark.parametrize("rule", list(RULES))
def test_layering(graph, rule):
    violations = RULES[rule](graph)
    assert not violations, f"{rule}:\n  " + "\n  ".join(violations)


# ---- the checker itself catches violations ---------------------------------------------------------
def synthetic(**texts: str) -> dict[str, set[str]]:
    """A graph from module texts; keys use ``__`` for dots, a trailing ``__init`` for packages."""
    modules = {}
    for key, text in texts.items():
        name = key.replace("__", ".")
        is_package = name.endswith(".init")
        modules[name.removesuffix(".init")] = ModuleSource(text, is_package)
    return import_graph(modules)


CLEAN = dict(
    wsn_common__init="",
    wsn_common__errors="",
    wsn_common__geometry="from .errors import WsnError\n",
    wsn_common__io__init="",
    wsn_common__io__zenoh_bus="import zenoh\nfrom wsn_common.geometry import Grid\n",
    ccd_server__init="",
    ccd_server__mapping__init="",
    ccd_server__mapping__cones="from wsn_common import geometry\n",
    ccd_server__service__init="",
    ccd_server__service__map_service="import asyncio\nfrom ..mapping import cones\n",
    ccd_server__tools__init="",
    ccd_server__tools__offline="from sensor_nodes.sonar import SonarSimulator\n",
    sensor_nodes__init="",
    sensor_nodes__sonar="from wsn_common.geometry import Grid\n",
    robot_client__init="",
    robot_client__follower="from . import kinematics\n",
    robot_client__kinematics="import numpy\n",
)


def test_checker_passes_a_clean_synthetic_tree():
    g = synthetic(**CLEAN)
    assert g["ccd_server.service.map_service"] == {"asyncio", "ccd_server.mapping.cones"}
    assert g["robot_client.follower"] == {"robot_client.kinematics"}
    assert g["wsn_common.geometry"] == {"wsn_common.errors"}
    for rule, check in RULES.items():
        assert check(g) == [], rule


@pytest.mark.parametrize("rule, change, expected", [
    ("wsn_common imports no process package",
     {"wsn_common__geometry": "def f():\n    from ccd_server.mapping import cones\n"},
     "wsn_common.geometry imports ccd_server.mapping.cones"),
    ("sensor_nodes / robot_client import only wsn_common and themselves",
     {"sensor_nodes__sonar": "import robot_client.kinematics\n"},
     "sensor_nodes.sonar imports robot_client.kinematics"),
    ("sensor_nodes / robot_client import only wsn_common and themselves",
     {"robot_client__follower": "class A:\n    def f(self):\n        import ccd_server.mapping.cones\n"},
     "robot_client.follower imports ccd_server.mapping.cones"),
    ("ccd_server imports nodes / robot only from ccd_server.tools",
     {"ccd_server__mapping__cones": "from sensor_nodes import sonar\n"},
     "ccd_server.mapping.cones imports sensor_nodes.sonar"),
    ("pure modules reach no zenoh, asyncio, io, service or cli",
     {"ccd_server__mapping__cones": "def f():\n    from ..service import map_service\n"},
     "ccd_server.mapping.cones -> ccd_server.service.map_service"),
    ("pure modules reach no zenoh, asyncio, io, service or cli",
     {"robot_client__kinematics": "import asyncio\n"},
     "robot_client.kinematics -> asyncio"),
    ("pure modules reach no zenoh, asyncio, io, service or cli",  # through a helper
     {"robot_client__kinematics": "from robot_client.cli import main\n",
      "robot_client__cli": "import zenoh\n"},
     "robot_client.follower -> robot_client.kinematics -> robot_client.cli"),
    ("pure modules reach no zenoh, asyncio, io, service or cli",  # through a parent __init__
     {"ccd_server__mapping__init": "import importlib\nimportlib.import_module('zenoh')\n"},
     "ccd_server.mapping.cones -> ccd_server.mapping -> zenoh"),
    ("no import cycles between sub-packages",
     {"wsn_common__errors": "from ccd_server.mapping.cones import ConeTable\n"},
     "cycle between ccd_server.mapping <-> wsn_common"),
])
def test_checker_catches_a_violation(rule, change, expected):
    g = synthetic(**{**CLEAN, **change})
    violations = RULES[rule](g)
    assert any(expected in v for v in violations), violations


def test_relative_import_beyond_the_top_is_an_error():
    with pytest.raises(ImportError, match="beyond"):
        imports_of("wsn_common.geometry", ModuleSource("from ... import x\n"), ())
