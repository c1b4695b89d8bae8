"""The package ships every sub-package, its layers import as designed, and CI runs the README's test command."""

import ast
import re
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(pyproject["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "polarbev").rglob("__init__.py")}
    found.add("polarbev.kernels")
    assert found <= listed, f"packages missing from pyproject.toml: {sorted(found - listed)}"


def test_ci_calls_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    match = re.search(r"# 2\. run the tests\n(.+)\n", readme)
    assert match, "the README must hold the test command under '# 2. run the tests'"
    ci_lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert match.group(1).strip() in ci_lines


def imported_modules(path: Path) -> set[str]:
    """Absolute module names a source file imports."""
    tree = ast.parse(path.read_text())
    names = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    return names | {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level == 0}


def test_kernels_import_nothing_from_polarbev():
    for path in (ROOT / "kernels").glob("*.py"):
        found = sorted(name for name in imported_modules(path) if name and name.split(".")[0] == "polarbev")
        assert not found, f"{path.name} imports {found}"


def test_only_the_runtime_reads_polarbev_environment_variables():
    readers = {
        path.relative_to(ROOT).as_posix()
        for folder in ("polarbev", "kernels")
        for path in (ROOT / folder).rglob("*.py")
        if "POLARBEV_" in path.read_text() and re.search(r"os\.environ|getenv", path.read_text())
    }
    assert readers <= {"polarbev/runtime.py"}, readers
