"""The import graph of the package, as docs/architecture.md draws it.

Every module's imports of physdepth modules (at module level and inside functions alike) are read
with `ast`, without importing anything. The test fails on

* an import circle between modules, or between subpackages;
* an import that runs up the floors: a module may import its own floor and the floors below it.

The floors, bottom first, are defined once, here (docs/architecture.md shows the same table).
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "physdepth"

# floor name → the modules or subpackages on it (prefixes of dotted names under physdepth.)
FLOORS: list[tuple[str, tuple[str, ...]]] = [
    ("core", ("config", "constants", "errors", "geometry", "rng", "signals")),
    ("files", ("files",)),
    ("physics", ("physics",)),
    ("data", ("data",)),
    ("models", ("models",)),
    ("losses", ("losses",)),
    ("evaluation", ("evaluation",)),
    ("runtime", ("runtime",)),
    ("export", ("export",)),
    ("training", ("training",)),
    ("experiments", ("experiments",)),
    ("demo", ("demo",)),
    ("cli", ("cli",)),
]
FRONT_DOOR = ("physdepth", "physdepth.__main__")   # may import anything; nothing imports them


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The physdepth modules that module ``name`` imports (a ``from pkg import sub`` counts as
    importing ``pkg.sub`` when that is a module)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in known else target)
    return {m for m in out if m == "physdepth" or m.startswith("physdepth.")}


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports(name, path, known) - {name} for name, path in mods.items()}


def floor_of(module: str) -> int | None:
    rest = module.removeprefix("physdepth.")
    for index, (_, members) in enumerate(FLOORS):
        if any(rest == m or rest.startswith(m + ".") for m in members):
            return index
    return None


def group_of(module: str) -> str:
    """The subpackage of a module (a core module is its own group)."""
    return module.removeprefix("physdepth.").split(".")[0]


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_every_module_has_a_floor():
    missing = [m for m in modules() if m not in FRONT_DOOR and floor_of(m) is None]
    assert not missing, f"modules on no floor (add them to FLOORS and docs/architecture.md): {missing}"


def test_no_import_circle_between_modules():
    found = cycles(graph())
    assert not found, "import circles between modules: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_import_circle_between_subpackages():
    edges: dict[str, set[str]] = {}
    for module, targets in graph().items():
        if module in FRONT_DOOR:
            continue
        edges.setdefault(group_of(module), set()).update(
            group_of(t) for t in targets if t not in FRONT_DOOR and group_of(t) != group_of(module))
    found = cycles(edges)
    assert not found, "import circles between subpackages: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_import_runs_up_the_floors():
    up = []
    for module, targets in sorted(graph().items()):
        if module in FRONT_DOOR:
            continue
        for target in sorted(targets):
            if target in FRONT_DOOR:
                up.append(f"{module} -> {target} (the front door)")
            elif floor_of(target) > floor_of(module):
                up.append(f"{module} ({FLOORS[floor_of(module)][0]}) -> {target} "
                          f"({FLOORS[floor_of(target)][0]})")
    assert not up, "imports that run up the floors:\n" + "\n".join(up)


def test_the_floors_table_in_docs_is_this_one():
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| floor")
            and not set(line) <= set("|- ")]
    table = [[cell.strip().strip("`") for cell in row.strip("|").split("|")][:2] for row in rows]
    expected = [[name, ", ".join(members)] for name, members in reversed(FLOORS)]
    assert table == expected, "docs/architecture.md's floor table differs from FLOORS"
