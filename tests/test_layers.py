"""The import contract: every layer imports only the layers below it (and itself).

Every module's imports are read from its syntax tree, those inside functions included, so a late
import does not hide a circle. The node packages are plugins: they see the ground floor and the
analysis helpers, never each other, never the link, the config or the run. Only ``pairings`` may
import both node packages, and the bridge finds a pairing through the registry, never by import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import ROOT

PACKAGES = ("hil_bridge", "plant_node", "controller_node", "pairings")

# Each unit and the units it may import, besides itself. Ordered bottom to top.
LAYERS: dict[str, frozenset[str]] = {}
for _unit, _below in (
    ("hil_bridge.core", ()),
    ("hil_bridge.board", ("hil_bridge.core",)),
    ("hil_bridge.link", ("hil_bridge.core", "hil_bridge.board")),
    ("hil_bridge.config", ("hil_bridge.core", "hil_bridge.board", "hil_bridge.link")),
    ("hil_bridge.analysis", ("hil_bridge.config",)),
    # The live view: the nodes (run) import its tap; its server reads taps and records only.
    ("hil_bridge.live", ("hil_bridge.analysis",)),
    ("hil_bridge.run", ("hil_bridge.live",)),
    ("hil_bridge.tools", ("hil_bridge.run",)),
    ("hil_bridge.cli", ("hil_bridge.tools",)),
):
    LAYERS[_unit] = frozenset(_below).union(*(LAYERS[b] for b in _below))
PLUGIN = frozenset({"hil_bridge.core", "hil_bridge.analysis"})
LAYERS["plant_node"] = PLUGIN
LAYERS["controller_node"] = PLUGIN
LAYERS["pairings"] = LAYERS["hil_bridge.run"] | {"hil_bridge.run", "plant_node", "controller_node"}
LAYERS["hil_bridge"] = frozenset()  # the package's __init__: nothing at import time


def unit_of(module: str) -> str | None:
    """The layer a dotted module name belongs to (None for a module outside the project)."""
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    if parts[0] != "hil_bridge" or len(parts) == 1:
        return parts[0]
    return f"hil_bridge.{parts[1]}"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imports(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """Every module ``source`` imports, with its line: top level and inside functions alike."""
    tree = ast.parse(source, module)
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against this module's package
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from hil_bridge import config` imports the module hil_bridge.config
            found += [(node.lineno, f"{base}.{a.name}" if unit_of(f"{base}.{a.name}") != unit_of(base)
                       or base in PACKAGES else base) for a in node.names]
    return found


def violations(path: Path, source: str | None = None) -> list[str]:
    """The imports of ``path`` (or of ``source`` read as if it were that file) that break the
    contract, as ``file:line: what``."""
    module = module_name(path)
    me = unit_of(module)
    assert me is not None and me in LAYERS, f"{path}: a module outside every layer"
    out = []
    text = path.read_text() if source is None else source
    for line, target in imports(text, module, path.name == "__init__.py"):
        unit = unit_of(target)
        if unit is None or unit == me:
            continue
        if unit not in LAYERS[me]:
            out.append(f"{path.relative_to(ROOT)}:{line}: {me} imports {target} ({unit} is not below it)")
    return out


def project_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_imports_only_downward() -> None:
    found = [v for path in project_modules() for v in violations(path)]
    assert not found, "upward or sideways imports:\n" + "\n".join(found)


def test_every_module_belongs_to_a_layer() -> None:
    assert {unit_of(module_name(p)) for p in project_modules()} <= set(LAYERS)


@pytest.mark.parametrize(("where", "line", "why"), [
    ("hil_bridge/core/signals.py", "from hil_bridge.config import Config", "core imports config"),
    ("hil_bridge/link/codec.py", "from hil_bridge.run import cores", "link imports run"),
    ("hil_bridge/board/chains.py", "    from hil_bridge.link.base import PeerLost", "a late import upward"),
    ("plant_node/quadrotor.py", "from controller_node import pid", "one node package imports the other"),
    ("controller_node/pid.py", "from hil_bridge.link import codec", "a plugin imports the link"),
    ("hil_bridge/run/cores.py", "import pairings.quadrotor", "the bridge imports a pairing"),
    ("hil_bridge/analysis/summary.py", "from ..tools import report", "a relative import upward"),
])
def test_the_contract_catches_an_added_upward_import(where: str, line: str, why: str) -> None:
    """The check is not vacuous: one such line added to a real module is reported (``why``)."""
    original = (ROOT / where).read_text()
    body = f"def _added() -> None:\n{line}\n" if line.startswith(" ") else f"{line}\n"
    assert not violations(ROOT / where)
    found = violations(ROOT / where, original + "\n" + body)
    added_at = original.count("\n") + 2 + line.startswith(" ")
    assert len(found) == 1 and f":{added_at}:" in found[0], (why, found)
