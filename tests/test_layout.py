"""The library's layout keeps its rules: read from the imports themselves, so a wrong-way import fails here."""

import ast
import re

from conftest import REPO

LIB = REPO / "mapstore"


def _modules():
    for p in sorted(LIB.rglob("*.py")):
        rel = p.relative_to(REPO).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        yield name, p


def _imports(path, name):
    """(imported mapstore module, line, inside a function?) for every import of a mapstore module."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    inside = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            inside |= {id(n) for n in ast.walk(fn)}
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - n.level + 1] + ([n.module] if n.module else []))
            if base == "mapstore" or base.startswith("mapstore."):
                if base != "mapstore" and (LIB.parent / base.replace(".", "/")).is_dir():
                    out.append((base, n.lineno, id(n) in inside))   # the package's __init__ runs too
                for a in n.names:
                    sub = f"{base}.{a.name}"
                    out.append((sub if (LIB.parent / (sub.replace(".", "/") + ".py")).exists()
                                or (LIB.parent / sub.replace(".", "/")).is_dir() else base, n.lineno, id(n) in inside))
        elif isinstance(n, ast.Import):
            out += [(a.name, n.lineno, id(n) in inside) for a in n.names if a.name.startswith("mapstore")]
    return out


GRAPH = {name: _imports(p, name) for name, p in _modules()}


def _in(mod, package):
    return mod == package or mod.startswith(package + ".")


def _violations(source_pkg, allowed):
    bad = []
    for name, imps in GRAPH.items():
        if not _in(name, source_pkg):
            continue
        for mod, line, _ in imps:
            if not any(_in(mod, a) for a in allowed):
                bad.append(f"{name}:{line} imports {mod}")
    return bad


def test_no_import_circle():
    graph = {n: {m for m, _, _ in imps if m in GRAPH and m != n} for n, imps in GRAPH.items()}
    state, cycles = {}, []

    def visit(n, path):
        state[n] = "open"
        for m in sorted(graph[n]):
            if state.get(m) == "open":
                cycles.append(" -> ".join(path[path.index(m):] + [m]))
            elif m not in state:
                visit(m, path + [m])
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, cycles


def test_no_library_import_hides_inside_a_function():
    hidden = [f"{n}:{line} imports {m}" for n, imps in GRAPH.items() for m, line, inside in imps if inside]
    assert not hidden, hidden


def test_stages_never_import_evaluation_outputs_or_synth():
    bad = [v for v in _violations("mapstore.stages", ["mapstore"])
           if any(k in v.split(" imports ")[1] for k in ("mapstore.evaluation", "mapstore.outputs", "mapstore.synth",
                                                         "mapstore.pipeline"))]
    assert not bad, bad


def test_synth_imports_only_taxonomy_and_geo():
    assert not _violations("mapstore.synth", ["mapstore.synth", "mapstore.taxonomy", "mapstore.geo",
                                              "mapstore.errors"])


def test_store_imports_nothing_above_it():
    # the leaves only (geo: the COLMAP model's local frame, store.colmap)
    assert not _violations("mapstore.store", ["mapstore.store", "mapstore.errors", "mapstore.taxonomy",
                                              "mapstore.geo"])


def test_leaves_import_no_other_part():
    for leaf in ("mapstore.taxonomy", "mapstore.errors", "mapstore.geo"):
        assert not _violations(leaf, [leaf]), leaf


def test_the_checker_sees_a_wrong_way_import(tmp_path):
    """The rules above would fail on a stage that imports evaluation (the checker is not blind)."""
    p = tmp_path / "bad.py"
    p.write_text("from mapstore.evaluation import signs\n\ndef f():\n    from mapstore.outputs import plots\n")
    imps = _imports(p, "mapstore.stages.bad")
    assert ("mapstore.evaluation.signs", 1, False) in imps and ("mapstore.outputs.plots", 4, True) in imps


def test_architecture_page_draws_every_folder():
    page = (REPO / "docs" / "architecture.md").read_text()
    layout = page[page.index("## Folders"):]
    for d in sorted(p.name for p in LIB.iterdir() if p.is_dir() and (p / "__init__.py").exists()):
        assert re.search(rf"^\s*{d}/", layout, re.M), f"mapstore/{d}/ is not drawn in docs/architecture.md"
