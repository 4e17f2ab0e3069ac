"""The house rules of docs/architecture.md, checked from the source alone (no imports of the project).

    python .ci/house.py            # prints every breach, exits 1 if there is one
    python .ci/house.py --root DIR # the same for another checkout (tests/test_architecture.py)

Rules (library = every module of the five packages miil_jax, robots, sims, hw, studies):
  lines       no library file over 700 lines
  function    no function or method over 100 lines (decorators included, docstring included)
  class       no class name defined in two library modules
  module      no two library modules of one name (`a/config.py` and `b/config.py`)
  probe       no `hasattr`/`getattr` on a driver (an argument or attribute named driver, drv, robot,
              `_driver` or `self.driver`): a driver's optional abilities are protocols in
              robots.interface, checked with isinstance
  contract    every library module named by some import-linter contract in pyproject.toml (as
              itself, its package, or a package above it)
"""

from __future__ import annotations

import argparse
import ast
import collections
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("miil_jax", "robots", "sims", "hw", "studies")
MAX_FILE_LINES = 700
MAX_FUNCTION_LINES = 100
DRIVER_NAMES = re.compile(r"(^|_)(driver|robot|drv)$")


def library_files(root: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for pkg in PACKAGES for p in (root / pkg).rglob("*.py"))


def module_name(root: pathlib.Path, path: pathlib.Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _probed_name(node: ast.expr) -> str | None:
    """The name a `hasattr(x, ...)`/`getattr(x, ...)` probes, when x names a driver."""
    if isinstance(node, ast.Name):
        name = node.id
    elif isinstance(node, ast.Attribute):
        name = node.attr
    else:
        return None
    return name if DRIVER_NAMES.search(name.lower()) else None


def check_file(root: pathlib.Path, path: pathlib.Path) -> list[str]:
    rel = path.relative_to(root)
    text = path.read_text()
    breaches = []
    n_lines = len(text.splitlines())
    if n_lines > MAX_FILE_LINES:
        breaches.append(f"lines     {rel}: {n_lines} lines (at most {MAX_FILE_LINES})")
    tree = ast.parse(text, str(rel))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = node.end_lineno - start + 1
            if length > MAX_FUNCTION_LINES:
                breaches.append(f"function  {rel}:{node.lineno} {node.name}: {length} lines "
                                f"(at most {MAX_FUNCTION_LINES})")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id in ("hasattr", "getattr") and node.args):
            probed = _probed_name(node.args[0])
            if probed is not None:
                breaches.append(f"probe     {rel}:{node.lineno} {node.func.id}({probed}, ...)")
    return breaches


def class_names(path: pathlib.Path) -> list[str]:
    tree = ast.parse(path.read_text())
    return [n.name for n in tree.body if isinstance(n, ast.ClassDef)]


def contract_modules(root: pathlib.Path) -> tuple[set[str], set[str]]:
    """The modules the contracts name, and the containers of the layered ones."""
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["importlinter"]
    named, all_containers = set(), set()
    for contract in config["contracts"]:
        containers = contract.get("containers", [""])
        all_containers.update(c for c in containers if c)
        for key in ("layers", "modules", "source_modules", "forbidden_modules"):
            for entry in contract.get(key, []):
                for name in re.split(r"[|:]", entry):
                    name = name.strip()
                    if not name:
                        continue
                    for container in containers:
                        named.add(f"{container}.{name}" if container else name)
    return named, all_containers


def covered(module: str, named: set[str], containers: set[str]) -> bool:
    """Named itself, or inside a named package that no contract opens as a container.

    The root packages are named by the root contract, which says nothing of their insides; and a
    container's contract must list its modules (naming `hw.ros` as a container does not place
    `hw.ros.tf`)."""
    parts = module.split(".")
    for i in range(len(parts), 1, -1):
        ancestor = ".".join(parts[:i])
        if ancestor in containers and ancestor != module:
            return False
        if ancestor in named:
            return True
    return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=pathlib.Path, default=ROOT, help="the checkout to check")
    root = parser.parse_args(argv).root.resolve()
    files = library_files(root)
    breaches = [b for path in files for b in check_file(root, path)]

    defined = collections.defaultdict(list)
    for path in files:
        for name in class_names(path):
            defined[name].append(module_name(root, path))
    breaches += [f"class     {name} defined in {', '.join(mods)}"
                 for name, mods in sorted(defined.items()) if len(mods) > 1]

    by_basename = collections.defaultdict(list)
    for path in files:
        if path.name != "__init__.py":
            by_basename[path.stem].append(module_name(root, path))
    breaches += [f"module    {name}: {', '.join(mods)}"
                 for name, mods in sorted(by_basename.items()) if len(mods) > 1]

    named, containers = contract_modules(root)
    breaches += [f"contract  {module_name(root, p)} is in no import-linter contract"
                 for p in files
                 if p.name != "__init__.py" and not covered(module_name(root, p), named, containers)]

    for line in breaches:
        print(line)
    counts = collections.Counter(b.split()[0] for b in breaches)
    summary = ", ".join(f"{n} {kind}" for kind, n in sorted(counts.items())) or "none"
    print(f"house: {len(files)} library files; breaches: {summary}", file=sys.stderr)
    return 1 if breaches else 0


if __name__ == "__main__":
    sys.exit(main())
