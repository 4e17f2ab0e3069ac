"""The repository's structure as tests: the import contract, no cycles, no private names across modules."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("miil_jax", "robots", "sims", "hw", "studies")
HOUSE = ROOT / ".ci" / "house.py"
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _modules(folders=PACKAGES):
    """``{dotted name: path}`` of every module of the repository's packages."""
    out = {}
    for package in folders:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _imports(name: str, path: Path):
    """``(imported module, imported name or None)`` of every import in a module, relative ones resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                yield base, alias.name


def _run_lint_imports(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(pythonpath))
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--config", str(cwd / "pyproject.toml")],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_no_private_name_is_imported_across_modules():
    """``from x import _name`` (and ``x._name`` on an imported module) only inside ``x`` itself;
    the benchmark scripts follow the rule too."""
    modules = _modules()
    offences = []
    for name, path in {**modules, **_modules(("benchmarks",))}.items():
        for module, imported in _imports(name, path):
            if imported and imported.startswith("_") and imported != "__future__" and module != name:
                if f"{module}.{imported}" not in modules:  # a private module of a package is allowed
                    offences.append(f"{name}: from {module} import {imported}")
        aliases = {}
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                for alias in node.names:
                    if f"{node.module}.{alias.name}" in modules:
                        aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in modules:
                        aliases[alias.asname or alias.name] = alias.name
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and f"{aliases[node.value.id]}.{node.attr}" not in modules
            ):
                offences.append(f"{name}: {node.value.id}.{node.attr}")
    assert not offences, "private names used across modules:\n" + "\n".join(offences)


def test_no_import_cycles():
    """The graph of imports among the repository's modules has no cycle (at any depth)."""
    modules = _modules()
    graph = {name: set() for name in modules}
    for name, path in modules.items():
        for module, imported in _imports(name, path):
            for target in (f"{module}.{imported}" if imported else None, module):
                if target in modules and target != name:
                    # importing a package's submodule runs the package's __init__ first; that is no edge
                    if not name.startswith(target + "."):
                        graph[name].add(target)
                    break
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycle = stack[stack.index(nxt) :] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_every_public_module_declares_all():
    missing = []
    for name, path in _modules().items():
        if any(part.startswith("_") and part != "__init__" for part in path.relative_to(ROOT).parts):
            continue
        tree = ast.parse(path.read_text())
        names = {t.id for n in tree.body if isinstance(n, ast.Assign | ast.AnnAssign) for t in _targets(n)}
        if "__all__" not in names:
            missing.append(name)
    assert not missing, f"modules without __all__: {missing}"


def _targets(node):
    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
    return [t for t in targets if isinstance(t, ast.Name)]


@pytest.mark.skipif(not LINT_IMPORTS.exists(), reason="import-linter is not installed (the test extra)")
def test_import_contract_holds_and_catches_a_core_module_importing_sims(tmp_path):
    """The contract in pyproject.toml is kept, and it breaks when ``miil_jax.model`` imports ``sims``."""
    kept = _run_lint_imports(ROOT, ROOT)
    assert kept.returncode == 0, kept.stdout[-3000:] + kept.stderr[-3000:]
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    model = tmp_path / "miil_jax" / "model.py"
    model.write_text(
        model.read_text().replace(
            "from miil_jax import _checks\n", "from miil_jax import _checks\nimport sims.abstract\n"
        )
    )
    broken = _run_lint_imports(tmp_path, tmp_path)
    assert broken.returncode != 0
    assert "miil_jax.model -> sims.abstract" in broken.stdout


def _run_house(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(HOUSE), "--root", str(root)], capture_output=True, text=True, timeout=120
    )


def test_house_rules_hold_and_catch_a_long_function_and_a_driver_probe(tmp_path):
    """``.ci/house.py`` (docs/architecture.md, "The house rules") passes on the repository, and
    fails on a copy with a 101-line function, a ``hasattr`` probe of a driver and a second class
    ``Arm``, naming each."""
    kept = _run_house(ROOT)
    assert kept.returncode == 0, kept.stdout[-3000:]
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    body = "".join(f"    x{i} = {i}\n" for i in range(99))
    probe = "def ready(driver):\n    return hasattr(driver, 'reconnect')\n"
    with open(tmp_path / "hw" / "executor.py", "a") as f:
        f.write(f"\n\ndef too_long():\n{body}    return x0\n\n\n{probe}\n\nclass Arm:\n    pass\n")
    broken = _run_house(tmp_path)
    assert broken.returncode == 1
    assert "too_long: 101 lines" in broken.stdout
    assert "hasattr(driver, ...)" in broken.stdout
    assert "class     Arm defined in hw.executor, robots.description" in broken.stdout


# Test files that test no one module: the structure itself, arms of any number of joints through
# every layer, and the engine's public API under hypothesis.
CROSS_CUTTING = {"test_architecture.py", "test_arms.py", "test_properties.py"}


def test_every_test_file_is_named_after_what_it_tests():
    """``tests/test_<name>[_<aspect>].py``: ``<name>`` a module or package of the library (a leading
    underscore dropped: ``test_checks`` for ``miil_jax._checks``) or the root's ``run.py``, so a
    module's tests are found by its name or its package's; the few that test across modules are
    listed in ``CROSS_CUTTING``."""
    names = {"run"}
    for path in _modules().values():
        names.update(part.lstrip("_") for part in path.relative_to(ROOT).with_suffix("").parts)
    names.discard("init")
    misnamed = []
    for path in sorted((ROOT / "tests").glob("test_*.py")):
        pieces = path.stem.removeprefix("test_").split("_")
        named = any("_".join(pieces[:i]) in names for i in range(len(pieces), 0, -1))
        if not named and path.name not in CROSS_CUTTING:
            misnamed.append(path.name)
    assert not misnamed, f"test files named after no module or package: {misnamed}"
    assert all((ROOT / "tests" / name).exists() for name in CROSS_CUTTING)

