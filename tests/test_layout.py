"""The README's layout table is the import graph of the code: each module's project imports, and
every arrow pointing down the table (no loop, nothing importing a module listed above it)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "utm_predict"
FOLDERS = ("cluster", "mavlink", "offline", "predict")


def _unit(module: str) -> str:
    """The README's name for a module: its folder with a slash, else its own name."""
    parts = module.split(".")[1:]
    return f"{parts[0]}/" if parts and parts[0] in FOLDERS else parts[0] if parts else ""


def code_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        relative = path.relative_to(ROOT).with_suffix("").parts
        module = ".".join(relative[:-1] if relative[-1] == "__init__" else relative)
        unit = _unit(module)
        if not unit:
            continue
        imports = graph.setdefault(unit, set())
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("utm_predict"):
                names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            for name in names:
                target = _unit(name) if name.startswith("utm_predict.") else ""
                exists = (PACKAGE / target.rstrip("/")).is_dir() or (PACKAGE / f"{target}.py").is_file()
                if target and target != unit and exists:
                    imports.add(target)
    return graph


def readme_table() -> list[tuple[list[str], set[str] | None]]:
    """(modules of a row, what the row says they import; None for "everything below"), top row first."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Layout\n"):text.index("\n## ", text.index("## Layout\n") + 1)]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        modules = [m.removesuffix(".py") for m in re.findall(r"`([^`]+)`", cells[0])]
        imports = cells[2]
        said = None if imports == "everything below" else (
            set() if imports == "nothing" else {i.strip() for i in re.sub(r" \([^)]*\)", "", imports).split(",")})
        rows.append((modules, said))
    return rows


def test_the_readme_layout_is_the_import_graph_and_every_arrow_points_down() -> None:
    graph, rows = code_graph(), readme_table()
    listed = [m for modules, _ in rows for m in modules]
    assert sorted(listed) == sorted(graph), "the table lists every module and folder once"
    for position, (modules, said) in enumerate(rows):
        below = {m for later, _ in rows[position + 1:] for m in later}
        for module in modules:
            assert graph[module] <= below, f"{module} imports {graph[module] - below}, not below it"
            if said is not None:
                if len(modules) == 1:
                    assert graph[module] == said, f"{module}: the README says {said}, the code {graph[module]}"
                else:
                    assert graph[module] <= said
