"""docs/ARCHITECTURE.md's import rules, read from the source: what each package may import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("model", "service", "modiff")

# package -> module prefixes it may import (its own included), as the module map says
ALLOWED = {
    "model/data": ("model.data", "model.skeleton", "model.runtime.trajectory", "model.runtime.normalization",
                   "model.runtime.quaternions"),
    "model/runtime": ("model.runtime", "model.skeleton"),
    "model/nn": ("model.nn", "model.runtime", "model.data", "model.skeleton"),
    "model/eval": ("model.eval", "model.runtime", "model.data", "model.skeleton", "model.nn"),
    "service": ("service", "model.runtime", "modiff.v1"),
}
LAZY_ONLY = {"model/eval": ("model.nn",)}  # allowed inside a function, never at module level


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(module, at module level) for every import of our packages in a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out += [(n, id(node) in top) for n in names if n.split(".")[0] in OURS]
    return out


def _matches(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_the_module_map_allows(package):
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        for module, top_level in _imports(path):
            if not _matches(module, ALLOWED[package]):
                bad.append(f"{path.relative_to(REPO)}: {module}")
            elif top_level and _matches(module, LAZY_ONLY.get(package, ())):
                bad.append(f"{path.relative_to(REPO)}: {module} at module level (only lazily)")
    assert not bad, "imports against docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_the_rule_sees_a_forbidden_import(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import numpy\nfrom model.nn.network import MoDiff\ndef f():\n    import model.data.clips\n")
    assert _imports(f) == [("model.nn.network", True), ("model.data.clips", False)]
    assert not _matches("model.nn.network", ALLOWED["model/runtime"])
