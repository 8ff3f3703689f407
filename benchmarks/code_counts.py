"""The sizes a maintainer meets: config fields, constructor parameters, and the longest classes, modules, functions.

    python benchmarks/code_counts.py [--check]

Counts, in koi_sb3/ and cli/: ``TrainConfig``'s fields, ``KOIDDPG``'s constructor parameters beside
SB3's ``DDPG``'s, and every class over 400 lines, module over 600 lines and function over 60 lines
(lines as the source spans them, docstrings included). ``--check`` exits 1 when any is over its limit
(45 fields, 25 parameters of KOIDDPG's own).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LIMITS = {"config_fields": 45, "own_parameters": 25, "class_lines": 400, "module_lines": 600, "function_lines": 60}


def long_definitions(paths: list[Path]) -> dict[str, list[tuple[str, int]]]:
    """``{"class"|"module"|"function": [(where, lines), ...]}`` over the limits, longest first."""
    found: dict[str, list[tuple[str, int]]] = {"class": [], "module": [], "function": []}
    for path in paths:
        source = path.read_text()
        name = str(path.relative_to(REPO))
        lines = len(source.splitlines())
        if lines > LIMITS["module_lines"]:
            found["module"].append((name, lines))
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                span = (node.end_lineno or node.lineno) - node.lineno + 1
                kind = "class" if isinstance(node, ast.ClassDef) else "function"
                if span > LIMITS[f"{kind}_lines"]:
                    found[kind].append((f"{name}:{node.lineno} {node.name}", span))
    return {kind: sorted(items, key=lambda item: -item[1]) for kind, items in found.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="exit 1 when a count is over its limit")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from stable_baselines3 import DDPG

    from koi_sb3.learner.algorithm import KOIDDPG
    from koi_sb3.runs.config import TrainConfig

    fields = len(dataclasses.fields(TrainConfig))
    ours = set(inspect.signature(KOIDDPG.__init__).parameters) - {"self"}
    own = sorted(ours - set(inspect.signature(DDPG.__init__).parameters))
    paths = sorted([*REPO.glob("koi_sb3/**/*.py"), *REPO.glob("cli/**/*.py")])
    long = long_definitions(paths)
    print(f"TrainConfig fields: {fields} (limit {LIMITS['config_fields']})")
    print(f"KOIDDPG parameters: {len(ours)}, {len(own)} of its own beyond DDPG's (limit {LIMITS['own_parameters']}): "
          f"{', '.join(own)}")
    for kind in ("class", "module", "function"):
        items = long[kind]
        print(f"{kind}s over {LIMITS[f'{kind}_lines']} lines: {len(items)}"
              + "".join(f"\n    {lines:4d}  {where}" for where, lines in items))
    over = fields > LIMITS["config_fields"] or len(own) > LIMITS["own_parameters"] or any(long.values())
    sys.exit(1 if args.check and over else 0)


if __name__ == "__main__":
    main()
