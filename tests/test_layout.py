"""The package's rooms import only the rooms before them: data flows env → synthesis → agent → run
(the loops that drive them) → analysis, and the shared modules at the top import no room."""

import ast
from pathlib import Path

import viewimag

ROOMS = ["envs", "synthesis", "agent", "run", "analysis", "benchmarks"]
SHARED = ["config", "device", "errors", "gl", "plotting"]


def imported_modules(path: Path) -> list[str]:
    """Every viewimag module a file imports, at the top or inside a function."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("viewimag"):
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names += [a.name for a in node.names if a.name.startswith("viewimag")]
    return names


def test_rooms_import_only_the_rooms_before_them_and_shared_modules_no_room():
    root = Path(viewimag.__file__).parent
    backward = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).parts
        if len(parts) > 1:
            rank = ROOMS.index(parts[0])
        elif path.stem in SHARED:
            rank = -1
        else:
            continue  # cli.py and __init__.py wire everything together
        for module in imported_modules(path):
            target = module.split(".")[1] if "." in module else ""
            if target in ROOMS and ROOMS.index(target) > rank:
                backward.append(f"{path.relative_to(root)} imports {module}")
    assert not backward, backward


def test_the_check_sees_an_import_inside_a_function(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from viewimag.analysis.results import plot\n")
    assert imported_modules(f) == ["viewimag.analysis.results"]
