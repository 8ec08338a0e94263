"""Structure metrics for the restructuring issue: run on any checkout.

    python tools/code_metrics.py [ROOT]

Prints the largest module and the longest function (lines), the number of
camera-kind string tests outside the camera classes, and for every scene-file
key the number of library modules (backend/, addon/) that spell it as a string
literal: the schema table should be the only one.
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


def main(root: Path):
    files = list(library_files(root))
    sizes = {f: len(f.read_text().splitlines()) for f in files}
    big = max(sizes, key=sizes.get)
    longest = (0, "")
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > longest[0]:
                    longest = (n, f"{f.relative_to(root)}:{node.name}")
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
