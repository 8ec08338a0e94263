"""Structure metrics of the code base: run on any checkout.

    python tools/code_metrics.py [ROOT]

Prints the largest module and the longest function (lines), the number of
camera-kind string tests outside the camera classes, and for every scene-file
key the number of library modules (backend/, addon/) that spell it as a string
literal: the schema table should be the only one.  ``tests/test_layers.py``
holds the limits on module and function length, counted as here.
"""
from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

SCENE_KEYS = ("shape", "voxel_size", "center", "kind", "file", "supersample", "name", "position",
              "look_at", "up", "focal_length", "radius", "pixels", "pitch", "distance",
              "distance_from_lens", "distance_to_detector", "focal_lengths", "pattern",
              "angular_basis", "angular_samples", "array_pitch", "rotation_oversample", "image",
              "weights", "bayer", "iterations", "beta", "l1", "potential", "delta", "subsets",
              "estimate_gains")
KIND_TEST = re.compile(r"""kind\s*(==|!=)\s*["'](single_lens|plenoptic|SINGLE_LENS|PLENOPTIC)["']"""
                       r"""|["'](single_lens|plenoptic|SINGLE_LENS|PLENOPTIC)["']\s*(==|!=)""")


def library_files(root: Path):
    for folder in ("backend", "addon"):
        yield from sorted((root / folder).rglob("*.py"))


def module_lines(path: Path) -> int:
    """Lines of the module at ``path``."""
    return len(path.read_text().splitlines())


def function_lengths(path: Path) -> list[tuple[int, str, int]]:
    """(lines from ``def`` to the last line of the body, name, first line) of every function of
    the module at ``path``: methods and nested functions too, each counted whole."""
    return [(node.end_lineno - node.lineno + 1, node.name, node.lineno)
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno is not None]


def main(root: Path):
    files = list(library_files(root))
    sizes = {f: module_lines(f) for f in files}
    big = max(sizes, key=lambda f: sizes[f])
    longest = (0, "")
    for f in files:
        for n, name, _ in function_lengths(f):
            if n > longest[0]:
                longest = (n, f"{f.relative_to(root)}:{name}")
    kind_tests = []
    for f in list(files) + sorted((root / "tools").glob("*.py")):
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if KIND_TEST.search(line):
                kind_tests.append(f"{f.relative_to(root)}:{i}")
    per_key = {}
    for key in SCENE_KEYS:
        pat = re.compile(r"""["']""" + re.escape(key) + r"""["']""")
        per_key[key] = sorted(str(f.relative_to(root)) for f in files if pat.search(f.read_text()))
    print(f"largest module: {big.relative_to(root)} ({sizes[big]} lines)")
    print(f"longest function: {longest[1]} ({longest[0]} lines)")
    print(f"camera-kind string tests: {len(kind_tests)}")
    for k in kind_tests:
        print(f"  {k}")
    counts = [len(v) for v in per_key.values()]
    print(f"modules naming a scene key: max {max(counts)}, mean {sum(counts) / len(counts):.2f}")
    for key, mods in per_key.items():
        print(f"  {key}: {len(mods)} {', '.join(mods)}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parent.parent))
