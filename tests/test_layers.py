"""The package's layers import downward only, and no two modules import each other (an `ast` scan).

geometry -> data -> models -> runs -> train, eval -> sim -> cli: a layer imports only those
before it (train and eval never each other); `errors` and `schemas` are importable by all;
`pipelines` (the converters) import geometry, data and schemas only. Function-local imports
count too. `python tests/test_layers.py` prints the package-level import graph (and the
function-local imports per file).
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# source folder -> the installed package it maps to (pyproject's package-dir)
SOURCES = {"geomola": "geomola", "cli": "geomola.cli", "pipelines": "geomola.pipelines", "schemas": "geomola.schemas"}
BASE = {"errors", "schemas"}
_BELOW_RUNS = BASE | {"geometry", "data", "models"}
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "schemas": {"errors"},
    "geometry": {"errors"},
    "data": BASE | {"geometry"},
    "models": BASE | {"geometry", "data"},
    "pipelines": BASE | {"geometry", "data"},
    "runs": _BELOW_RUNS,
    "train": _BELOW_RUNS | {"runs"},
    "eval": _BELOW_RUNS | {"runs"},
    "sim": _BELOW_RUNS | {"runs", "eval", "pipelines"},
}
TOP = {"cli", "demo", "geomola"}  # the command line, the demo and the package's lazy facade import anything


@dataclass(frozen=True)
class Import:
    """One import statement of ours: which module imports which, and whether inside a function."""

    source: str  # importing module, e.g. geomola.train.policy
    target: str  # imported module or name, e.g. geomola.runs.samples
    path: str  # file, relative to the repository
    line: int
    local: bool  # inside a function


def module_name(path: Path) -> str:
    """The installed module name of a source file."""
    rel = path.relative_to(ROOT)
    parts = [SOURCES[rel.parts[0]], *rel.with_suffix("").parts[1:]]
    name = ".".join(parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def layer(module: str) -> str:
    """geomola.train.policy -> train; geomola.errors -> errors; geomola -> geomola; geomola.demo -> demo."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "geomola"


def scan() -> list[Import]:
    """Every import of a geomola module in the package's source folders."""
    found: list[Import] = []
    for folder in SOURCES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            mod = module_name(path)
            package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
            tree = ast.parse(path.read_text(), str(path))

            def visit(node: ast.AST, local: bool) -> None:
                for child in ast.iter_child_nodes(node):
                    targets: list[str] = []
                    if isinstance(child, ast.Import):
                        targets = [a.name for a in child.names]
                    elif isinstance(child, ast.ImportFrom):
                        if child.level:
                            base = package.split(".")[: len(package.split(".")) - child.level + 1]
                            stem = ".".join(base + ([child.module] if child.module else []))
                        else:
                            stem = child.module or ""
                        # `from geomola.train import policy` imports the submodule geomola.train.policy
                        targets = [f"{stem}.{a.name}" if stem.count(".") < 2 else stem for a in child.names]
                    for t in targets:
                        if t == "geomola" or t.startswith("geomola."):
                            found.append(Import(mod, t, str(path.relative_to(ROOT)), child.lineno, local))
                    visit(child, local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

            visit(tree, False)
    return found


def violations(imports: list[Import]) -> list[str]:
    """Imports that go up or sideways, one line each."""
    bad = []
    for imp in imports:
        src, dst = layer(imp.source), layer(imp.target)
        if src in TOP or src == dst or imp.target == "geomola":
            continue
        if dst not in ALLOWED.get(src, set()):
            where = "function-local " if imp.local else ""
            bad.append(f"{imp.path}:{imp.line}: {where}import of {imp.target} ({src} -> {dst})")
    return list(dict.fromkeys(bad))  # `from m import a, b` is one statement


def _modules() -> set[str]:
    return {module_name(p) for folder in SOURCES for p in (ROOT / folder).rglob("*.py")}


def cycles(imports: list[Import], known: set[str] | None = None) -> list[list[str]]:
    """Module-level import cycles (function-local imports included), each as a list of modules."""
    known = _modules() if known is None else known
    graph: dict[str, set[str]] = {}
    for imp in imports:
        target = imp.target if imp.target in known else imp.target.rsplit(".", 1)[0]
        if target in known and target != imp.source and not imp.source.startswith(target + "."):
            graph.setdefault(imp.source, set()).add(target)
    found, state = [], {}

    def dfs(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                dfs(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            dfs(node, [])
    # a package importing its own submodules (e.g. runs/__init__ -> runs.presets -> runs.config) is no cycle
    return [c for c in found if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(c, c[1:]))]


def layer_graph(imports: list[Import]) -> Counter:
    """(importing layer, imported layer) -> number of import statements, across layers only."""
    statements = {
        (i.path, i.line, layer(i.source), layer(i.target)) for i in imports if layer(i.source) != layer(i.target)
    }
    return Counter((a, b) for _, _, a, b in statements)


# ----------------------------------------------------------------------------- tests
def test_layers_import_downward_only():
    bad = violations(scan())
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def test_no_module_import_cycles():
    found = cycles(scan())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_the_scan_sees_an_upward_and_a_function_local_import():
    """The checker itself: a planted upward import inside a function is reported."""
    planted = [
        Import("geomola.data.x", "geomola.train.loop", "geomola/data/x.py", 3, True),
        Import("geomola.train.x", "geomola.eval.offline", "geomola/train/x.py", 4, False),
        Import("geomola.train.x", "geomola.runs.samples", "geomola/train/x.py", 5, False),
    ]
    bad = violations(planted)
    assert len(bad) == 2 and "function-local" in bad[0] and "(train -> eval)" in bad[1]
    two = [
        Import("geomola.eval.a", "geomola.eval.b", "a", 1, False),
        Import("geomola.eval.b", "geomola.eval.a", "b", 1, True),
    ]
    names = {"geomola.eval.a", "geomola.eval.b"}
    assert cycles(two, names) == [["geomola.eval.a", "geomola.eval.b", "geomola.eval.a"]] and not cycles(two[:1], names)
    assert any(i.local for i in scan())  # the scan reads function bodies (the CLI imports lazily)


if __name__ == "__main__":
    imports = scan()
    print("package-level import graph (importing layer -> imported layer: import statements)")
    for (a, b), n in sorted(layer_graph(imports).items()):
        print(f"  {a:10s} -> {b:10s} {n}")
    local = Counter(path for path, _ in {(i.path, i.line) for i in imports if i.local})
    print(f"function-local imports of geomola modules: {sum(local.values())}")
    for path, n in local.most_common():
        print(f"  {path}: {n}")
    problems = violations(imports) + [" -> ".join(c) for c in cycles(imports)]
    print("violations:", len(problems))
    for p in problems:
        print("  " + p)
    sys.exit(1 if problems else 0)
