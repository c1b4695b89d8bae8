"""The package ships every sub-package, and CI runs the README's test command."""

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
