"""The house's structure rules, checked from the source: sizes, import circles, layers.

    python tests/structure.py [PACKAGE_DIR]    # prints every violation; exit 1 when there is one

Rules (issue 13, architecture.md): no module over 600 lines; no function over 80 lines except compiled
kernels (numba-decorated); no import circle between modules, lazy imports included; no import from a
lower layer to a higher one (``FORBIDDEN``); argparse only in ``cli/``; the core never imports rerun or
viser. ``tests/test_structure.py`` asserts each rule.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
KERNEL_DECORATORS = ("njit", "jit", "vectorize", "guvectorize", "cfunc", "stencil")

_TOP = ("eval", "bench", "cli")
_VIEW = ("viz", "rerun", "viser")
# a module of the first package (or module) must not import any of the listed ones
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "io": ("perception", "estimation", "pipeline", "runtime", "control", "sim", "mapping", *_TOP, *_VIEW),
    "perception": ("io", "estimation", "pipeline", "runtime", "control", "sim", "mapping", *_TOP, *_VIEW),
    "estimation": ("io", "pipeline", "runtime", "control", "sim", "mapping", *_TOP, *_VIEW),
    "pipeline": ("io", "runtime", "control", "sim", "mapping", *_TOP, *_VIEW),
    "stages": ("io", "pipeline", "runtime", "control", "sim", "mapping", *_TOP, *_VIEW),
    "control": ("runtime", "sim", "mapping", *_TOP, *_VIEW),
    "mapping": ("runtime", "sim", "control", *_TOP, *_VIEW),
    "sim": ("runtime", "mapping", "pipeline", *_TOP, *_VIEW),
    "runtime": (*_TOP, *_VIEW),
}
CORE = ("events", "errors", "messages", "geometry", "config", "camera", "rig", "report", "observe",
        "io", "perception", "estimation", "stages", "pipeline", "control", "mapping", "sim", "runtime")


def modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under the package directory ``root``."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _rel(p: Path) -> str:
    """``evperiscope/io/ros2.py`` whatever the checkout's location."""
    parts = p.parts
    return "/".join(parts[len(parts) - 1 - parts[::-1].index("evperiscope"):]) if "evperiscope" in parts else str(p)


def _is_kernel(fn: ast.AST) -> bool:
    for d in getattr(fn, "decorator_list", []):
        text = ast.unparse(d)
        if any(k in text for k in KERNEL_DECORATORS):
            return True
    return False


def long_modules(mods: dict[str, Path]) -> list[str]:
    out = []
    for name, p in mods.items():
        n = len(p.read_text().splitlines())
        if n > MAX_MODULE_LINES:
            out.append(f"{_rel(p)}: {n} lines (> {MAX_MODULE_LINES})")
    return out


def long_functions(mods: dict[str, Path]) -> list[str]:
    out = []
    for p in mods.values():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_kernel(node):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{_rel(p)}:{node.lineno} {node.name}: {n} lines (> {MAX_FUNCTION_LINES})")
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                skip.update(id(n) for n in ast.walk(sub))
    return skip


def imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Every module ``name`` imports (resolved to package modules, or the top name of a third party)."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_nodes(tree)
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                out.add(a.name if a.name in mods else a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.add(sub if sub in mods else (target if target in mods else target.split(".")[0]))
    out.discard(name)
    return out


def graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    return {n: imports(n, p, mods) for n, p in mods.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in g:
        if root in index:
            continue
        work = [(root, iter(sorted(g[root] & g.keys())))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter
                counter += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(g[w] & g.keys()))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def _area(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def layer_violations(g: dict[str, set[str]]) -> list[str]:
    out = []
    for mod, deps in sorted(g.items()):
        area = _area(mod)
        for dep in sorted(deps):
            target = _area(dep) if dep.startswith("evperiscope.") else dep
            if target in FORBIDDEN.get(area, ()):
                out.append(f"{mod} imports {dep} ({area} -> {target})")
            if area in CORE and target in ("rerun", "viser"):
                out.append(f"{mod} imports {dep} (the core never imports a viewer)")
            if target == "argparse" and area != "cli":
                out.append(f"{mod} imports argparse (argparse only in cli/)")
    return sorted(set(out))


def argparse_outside_cli(mods: dict[str, Path]) -> list[str]:
    """Modules outside ``cli/`` that declare command-line arguments (``.add_argument(...)`` calls)."""
    out = []
    for name, p in mods.items():
        if _area(name) == "cli":
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                    and node.func.attr in ("add_argument", "add_parser", "add_subparsers"):
                out.append(f"{name} declares command-line arguments (argparse only in cli/)")
                break
    return out


def report(root: Path) -> dict[str, list[str]]:
    mods = modules(root)
    g = graph(mods)
    return {"modules over the line limit": long_modules(mods),
            "functions over the line limit": long_functions(mods),
            "import circles": [" <-> ".join(c) for c in cycles(g)],
            "layer violations": sorted(set(layer_violations(g) + argparse_outside_cli(mods)))}


def main(argv: list[str]) -> int:
    root = Path(argv[0]) if argv else Path("evperiscope")
    bad = 0
    for title, items in report(root).items():
        print(f"{title}: {len(items)}")
        for it in items:
            print(f"  {it}")
        bad += len(items)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
