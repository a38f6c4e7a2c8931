"""Every script of ``benchmarks/`` runs against the installed package: no ``sys.path`` edits, only public names of
``langocc`` that exist, and sibling imports only of scripts that are there."""
import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
SCRIPTS = sorted(BENCH.glob("*.py"))


def test_there_are_scripts():
    assert len(SCRIPTS) >= 10


def top_level_names(path: Path) -> set:
    """Functions, classes and assigned names a script defines at its top level."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names.update(t.id for t in targets if isinstance(t, ast.Name))
    return names


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_a_script_imports_only_public_names_of_the_package(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", None) == "sys":
            pytest.fail(f"{path.name}:{node.lineno}: edits or reads sys.path")
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("langocc"):
                    assert not any(p.startswith("_") for p in alias.name.split(".")), f"{path.name}: {alias.name}"
                    importlib.import_module(alias.name)
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module.startswith("langocc"):
                assert not any(p.startswith("_") for p in node.module.split(".")), f"{path.name}: {node.module}"
                mod = importlib.import_module(node.module)
                for alias in node.names:
                    assert not alias.name.startswith("_"), f"{path.name}:{node.lineno}: private {alias.name}"
                    assert hasattr(mod, alias.name), f"{path.name}:{node.lineno}: {node.module} has no {alias.name}"
            elif (BENCH / f"{node.module}.py").exists():  # a script beside it (its folder is sys.path[0])
                defined = top_level_names(BENCH / f"{node.module}.py")
                for alias in node.names:
                    assert not alias.name.startswith("_"), f"{path.name}:{node.lineno}: private {alias.name}"
                    assert alias.name in defined, f"{path.name}:{node.lineno}: {node.module}.py has no {alias.name}"
            else:
                top = node.module.split(".")[0]
                assert top == "__future__" or importlib.util.find_spec(top), f"{path.name}: no module {top}"
