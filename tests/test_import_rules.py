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
    "modiff/client": ("modiff.client", "modiff.v1"),  # what a user installs to call a server: no model, no service
}
LAZY_ONLY = {"model/eval": ("model.nn",)}  # allowed inside a function, never at module level

# Inside service/: the engine side, the only modules that import model.runtime (runtime_api hands the
# few runtime names the schemas, settings and server need to everything else).
RUNTIME_SIDE = ("service/engine.py", "service/served_model.py", "service/model_info.py", "service/bvh_export.py",
                "service/batcher.py", "service/tickets.py", "service/instrumented.py", "service/capacity.py",
                "service/streams.py", "service/runtime_api.py", "service/model_worker.py")
# The transports: they talk to the engine only (and read service.schemas).
TRANSPORTS = ("service/routers/", "service/app.py", "service/grpc_servicer.py", "service/grpc_interceptors.py",
              "service/grpc_server.py")
# What a transport never imports: the runtime, its names, and the engine's inside.
TRANSPORT_FORBIDDEN = ("model.runtime", "service.runtime_api", "service.batcher", "service.tickets",
                       "service.instrumented", "service.capacity", "service.model_info", "service.bvh_export",
                       "service.model_worker")
# What a transport never reads: the engine's bundle and the bundle's manifest (it asks engine.model()).
TRANSPORT_FORBIDDEN_ATTRIBUTES = ("bundle", "manifest")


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


def test_no_test_imports_bench_outside_tests_bench():
    """Test support lives under tests/: only tests/bench (the tests of the benchmark code itself)
    imports a ``bench`` module; the live server the reliability tests start, and its metrics, are
    tests/fixtures/live.py (which the benchmarks import in turn)."""
    bad = []
    for path in sorted((REPO / "tests").rglob("*.py")):
        if (REPO / "tests" / "bench") in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
            bad += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names if n.split(".")[0] == "bench"]
    assert not bad, "bench imported outside tests/bench:\n" + "\n".join(bad)


def _is_transport(rel: str) -> bool:
    return any(rel == t or (t.endswith("/") and rel.startswith(t)) for t in TRANSPORTS)


def _service_violations(path: Path, rel: str) -> list[str]:
    """What a file of service/ (at ``rel``) does against the engine-side and transport rules."""
    bad = []
    modules = [m for m, _ in _imports(path)]
    if rel not in RUNTIME_SIDE:
        bad += [f"{rel}: {m} (only the engine side imports the runtime)" for m in modules
                if _matches(m, ("model.runtime",))]
    if _is_transport(rel):
        bad += [f"{rel}: {m} (a transport asks the engine)" for m in modules
                if _matches(m, TRANSPORT_FORBIDDEN) and not _matches(m, ("model.runtime",))]
        tree = ast.parse(path.read_text(encoding="utf-8"))
        bad += [f"{rel}:{n.lineno}: .{n.attr} (a transport asks engine.model())" for n in ast.walk(tree)
                if isinstance(n, ast.Attribute) and n.attr in TRANSPORT_FORBIDDEN_ATTRIBUTES]
    return bad


def test_only_the_engine_side_imports_the_runtime_and_transports_ask_the_engine():
    bad = []
    for path in sorted((REPO / "service").rglob("*.py")):
        bad += _service_violations(path, path.relative_to(REPO).as_posix())
    assert not bad, "service/ against docs/ARCHITECTURE.md's import rules:\n" + "\n".join(bad)


def test_the_service_rule_lists_real_modules():
    files = {p.relative_to(REPO).as_posix() for p in (REPO / "service").rglob("*.py")}
    assert set(RUNTIME_SIDE) <= files, set(RUNTIME_SIDE) - files
    assert all(any(_is_transport(f) and f.startswith(t) for f in files) for t in TRANSPORTS)
    assert _is_transport("service/routers/stream_ws.py") and not _is_transport("service/engine.py")


def test_the_service_rule_sees_a_transport_that_reaches_past_the_engine(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("from model.runtime.commands import COMMANDS\nfrom service.batcher import Batcher\n"
                 "from service.engine import Engine\n"
                 "def f(engine):\n    import service.runtime_api\n    return engine.bundle.manifest.fps\n")
    bad = _service_violations(f, "service/routers/x.py")
    assert [b.split(" (")[0] for b in bad] == [
        "service/routers/x.py: model.runtime.commands", "service/routers/x.py: service.batcher",
        "service/routers/x.py: service.runtime_api", "service/routers/x.py:6: .manifest",
        "service/routers/x.py:6: .bundle"], bad
    assert _service_violations(f, "service/engine.py") == []  # the engine side may
    schemas_like = _service_violations(f, "service/schemas/x.py")  # neither side: runtime names via runtime_api
    assert schemas_like == ["service/schemas/x.py: model.runtime.commands (only the engine side imports the runtime)"]


def _our_modules(root: Path) -> dict[str, Path]:
    """Every module of our packages under ``root`` by dotted name (a package by its ``__init__.py``)."""
    files = {}
    for top in OURS:
        for path in sorted((root / top).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return files


def _import_graph(files: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the modules of ``files`` it imports, at module level or inside a function (``from P
    import m`` counts as importing ``P.m`` when that is a module; a name is its nearest module)."""
    graph = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            for name in names:
                while name and name not in files:
                    name = name.rpartition(".")[0]
                if name and name != module:
                    targets.add(name)
        graph[module] = targets
    return graph


def _import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of a graph: its strongly connected components of more than one module
    (Tarjan's algorithm, iterative), each sorted, in sorted order."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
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
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
    return sorted(cycles)


def test_no_import_cycles_among_our_modules():
    """No module of model/, service/ or modiff/ reaches itself through imports, whether at module
    level or inside a function (a lazy import only hides a cycle until the function runs)."""
    cycles = _import_cycles(_import_graph(_our_modules(REPO)))
    assert not cycles, "import cycles (shared pieces belong in a module both import):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_the_cycle_rule_sees_a_cycle_through_a_function_level_import(tmp_path):
    (tmp_path / "model" / "nn").mkdir(parents=True)
    (tmp_path / "service").mkdir()
    (tmp_path / "model" / "__init__.py").write_text("")
    (tmp_path / "model" / "nn" / "__init__.py").write_text("")
    (tmp_path / "model" / "nn" / "a.py").write_text("from model.nn.b import helper\n")
    (tmp_path / "model" / "nn" / "b.py").write_text("def helper():\n    from model.nn import c\n")
    (tmp_path / "model" / "nn" / "c.py").write_text("import numpy\nfrom model.nn.a import _private\n")
    (tmp_path / "service" / "d.py").write_text("from model.nn.a import x\n")  # into the cycle, not on it
    graph = _import_graph(_our_modules(tmp_path))
    assert graph["model.nn.b"] == {"model.nn.c"} and graph["service.d"] == {"model.nn.a"}
    assert _import_cycles(graph) == [["model.nn.a", "model.nn.b", "model.nn.c"]]
    (tmp_path / "model" / "nn" / "b.py").write_text("def helper():\n    pass\n")
    assert _import_cycles(_import_graph(_our_modules(tmp_path))) == []
