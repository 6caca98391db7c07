"""The package's rooms import only the rooms before them: data flows env → synthesis → agent → run
(the loops that drive them) → analysis, the command line imports them all, and the shared modules at
the top import no room."""

import ast
from pathlib import Path

import viewimag

ROOMS = ["envs", "synthesis", "agent", "run", "analysis", "benchmarks", "cli"]
SHARED = ["config", "device", "errors", "gl", "plotting"]
ROOT = Path(viewimag.__file__).parent


def imported_modules(source: str, package: list[str]) -> list[str]:
    """Every viewimag module a module of ``package`` (["viewimag", "run"]) imports, at the top or inside a
    function, relative imports resolved (``from viewimag import analysis`` counts as ``viewimag.analysis``)."""
    names = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            base = ".".join(package[:len(package) - node.level + 1]) if node.level else ""
            module = ".".join(x for x in (base, node.module) if x)
            if module == "viewimag":
                names += [f"viewimag.{a.name}" for a in node.names]
            elif module.startswith("viewimag."):
                names.append(module)
        elif isinstance(node, ast.Import):
            names += [a.name for a in node.names if a.name.startswith("viewimag.")]
    return names


def rank(path: Path) -> int:
    parts = path.relative_to(ROOT).parts
    if len(parts) > 1:
        return ROOMS.index(parts[0])
    if path.stem in SHARED:
        return -1
    if path.stem == "cli":
        return ROOMS.index("cli")
    assert path.stem == "__init__", f"{path.name}: a top-level module that is neither a room nor shared (add it)"
    return -1


def test_rooms_import_only_the_rooms_before_them_and_shared_modules_no_room():
    backward = []
    for path in sorted(ROOT.rglob("*.py")):
        for module in imported_modules(path.read_text(), ["viewimag", *path.relative_to(ROOT).parent.parts]):
            target = module.split(".")[1]
            if target in ROOMS and ROOMS.index(target) > rank(path):
                backward.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not backward, backward


def test_the_check_sees_imports_inside_functions_relative_ones_and_bare_package_ones():
    source = ("def g():\n    from viewimag.analysis.results import plot\n"
              "from ..analysis import learning\nfrom .replay import EpisodeReplay\nfrom viewimag import cli\n")
    assert imported_modules(source, ["viewimag", "run"]) == [
        "viewimag.analysis", "viewimag.run.replay", "viewimag.cli", "viewimag.analysis.results"]
