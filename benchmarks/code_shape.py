"""The shape of the package's code: module sizes, the longest functions, exported names.

Prints, for the source tree given (default: the package next to this script), the
lines of each module of ``torchrl_fl.experiments``, the ten longest functions of the
whole package, every function over 100 lines, and the number of names in
``torchrl_fl.experiments.__all__`` (read from the source, nothing is imported).
Run it on two checkouts to compare them::

    python benchmarks/code_shape.py --root path/to/checkout/torchrl_fl
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path


def functions(root: Path):
    """Yield ``(lines, "module:qualname")`` for every function under ``root``."""
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        module = path.relative_to(root.parent).with_suffix("").as_posix().replace("/", ".")

        yield from _walk(tree, module, "")


def _walk(node, module: str, prefix: str):
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = f"{prefix}{child.name}"
            yield child.end_lineno - child.lineno + 1, f"{module}:{name}"
            yield from _walk(child, module, f"{name}.")
        elif isinstance(child, ast.ClassDef):
            yield from _walk(child, module, f"{prefix}{child.name}.")


def exported(init: Path) -> int:
    """The number of names in the ``__all__`` list of ``init``."""
    for node in ast.parse(init.read_text()).body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return len(ast.literal_eval(node.value))
    return 0


def exported_by_modules(package: Path) -> int:
    """Names in the ``__all__`` lists of every module of ``package``, summed."""
    return sum(exported(p) for p in sorted(package.rglob("*.py")))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).parents[1] / "torchrl_fl")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    experiments = args.root / "experiments"
    modules = {p.relative_to(experiments).as_posix(): len(p.read_text().splitlines())
               for p in sorted(experiments.rglob("*.py"))}
    ranked = sorted(functions(args.root), reverse=True)
    shape = {
        "experiments_modules": modules,
        "experiments_lines": sum(modules.values()),
        "package_lines": sum(len(p.read_text().splitlines()) for p in args.root.rglob("*.py")),
        "longest_functions": ranked[:10],
        "over_100_lines": [f for f in ranked if f[0] > 100],
        "experiments_all": exported(experiments / "__init__.py"),
        "experiments_module_all": exported_by_modules(experiments),
    }
    if args.json:
        print(json.dumps(shape, indent=1))
        return
    print(f"{'module':<32}{'lines':>7}")
    for name, lines in modules.items():
        print(f"{name:<32}{lines:>7}")
    print(f"{'experiments/ total':<32}{shape['experiments_lines']:>7}   "
          f"(package {shape['package_lines']})")
    print("\nten longest functions:")
    for lines, name in shape["longest_functions"]:
        print(f"{lines:>5}  {name}")
    print(f"\nfunctions over 100 lines: {len(shape['over_100_lines'])}")
    print(f"names in experiments.__all__: {shape['experiments_all']}; in the __all__ of its "
          f"modules, summed: {shape['experiments_module_all']}")


if __name__ == "__main__":
    main()
