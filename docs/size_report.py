"""Print the module and function size limits of ``pipeline/`` and what breaks them.

The structure rule (docs/ARCHITECTURE.md): no module over ``--max-module`` lines (800),
no function over ``--max-function`` lines (100) outside numba kernels (functions
decorated with ``numba.njit``/``jit``/``vectorize``, whose loops are the maths and stay
in one piece for the compiler).  Run from the repository root::

    .venv/bin/python docs/size_report.py            # exit 1 when a limit is broken
    .venv/bin/python docs/size_report.py --top 15   # also the largest modules/functions
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

KERNEL_DECORATORS = {"njit", "jit", "vectorize", "guvectorize", "generated_jit", "cfunc"}


def _decorator_name(node: ast.expr) -> str:
    if isinstance(node, ast.Call):
        node = node.func
    if isinstance(node, ast.Attribute):
        return node.attr
    return node.id if isinstance(node, ast.Name) else ""


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines, is_kernel) of every function, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.ClassDef):
            yield from _functions(node, f"{prefix}{node.name}.")
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            kernel = any(_decorator_name(d) in KERNEL_DECORATORS for d in node.decorator_list)
            yield f"{prefix}{node.name}", node.end_lineno - node.lineno + 1, kernel
            yield from _functions(node, f"{prefix}{node.name}.")


def scan(root: Path) -> tuple[list[tuple[str, int]], list[tuple[str, int, bool]]]:
    """Module line counts and function sizes of every ``.py`` file under ``root``."""
    modules, functions = [], []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        modules.append((str(path), text.count("\n") + 1))
        for name, n, kernel in _functions(ast.parse(text)):
            functions.append((f"{path}:{name}", n, kernel))
    return modules, functions


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("pipeline"))
    ap.add_argument("--max-module", type=int, default=800)
    ap.add_argument("--max-function", type=int, default=100)
    ap.add_argument("--top", type=int, default=0, help="also list the N largest of each")
    args = ap.parse_args(argv)
    modules, functions = scan(args.root)
    big_modules = [(p, n) for p, n in modules if n > args.max_module]
    big_functions = [(p, n) for p, n, k in functions if n > args.max_function and not k]
    print(f"{len(modules)} modules, {len(functions)} functions "
          f"({sum(k for *_, k in functions)} numba kernels) under {args.root}/")
    print(f"modules over {args.max_module} lines: {len(big_modules)}")
    for p, n in sorted(big_modules, key=lambda r: -r[1]):
        print(f"  {n:5d}  {p}")
    print(f"functions over {args.max_function} lines (numba kernels aside): {len(big_functions)}")
    for p, n in sorted(big_functions, key=lambda r: -r[1]):
        print(f"  {n:5d}  {p}")
    if args.top:
        print("largest modules:")
        for p, n in sorted(modules, key=lambda r: -r[1])[: args.top]:
            print(f"  {n:5d}  {p}")
        print("largest functions:")
        for p, n, k in sorted(functions, key=lambda r: -r[1])[: args.top]:
            print(f"  {n:5d}  {p}{'  (numba kernel)' if k else ''}")
    return 1 if big_modules or big_functions else 0


if __name__ == "__main__":
    sys.exit(main())
