"""The architecture, read from the source (no Blender, no OpenCL): every import of backend/,
addon/, experiments/ and oracles/ — also those inside functions, relative or absolute — as
arrows between modules, checked against the layers; and the size limits of modules and
functions (counted as ``tools/code_metrics.py`` counts them)."""
from __future__ import annotations

import ast
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = "flame_tomography"                  # the repository root is this package (pyproject)
sys.path.insert(0, str(REPO / "tools"))
import code_metrics  # noqa: E402

#: backend's packages and top-level modules, top to bottom: a module imports only those of the
#: layers below its own (modules of one package import each other freely; the ones named in
#: one layer are peers, which never import each other)
LAYERS = [
    ("cli",),
    ("sequence", "design", "calibration"),
    ("solver",),
    ("simulate", "preview"),
    ("measurements",),
    ("scene",),
    ("model",),
    ("files",),
    ("progress",),
]
RANK = {unit: rank for rank, layer in enumerate(LAYERS) for unit in layer}
MAX_TOP_LEVEL_MODULES = 6                     # .py files directly under backend/, its __init__.py aside
MAX_MODULE_LINES = 800
MAX_FUNCTION_LINES = 80


def module_name(path: Path) -> str:
    """The dotted name of the module at ``path`` (a package: its ``__init__.py``)."""
    parts = path.relative_to(REPO).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((PACKAGE, *parts))


def is_module(name: str) -> bool:
    """Whether ``name`` is a module or package of the repository."""
    parts = name.split(".")
    if parts[0] != PACKAGE:
        return False
    base = REPO.joinpath(*parts[1:])
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def imports(path: Path) -> list[tuple[str, int]]:
    """(the module imported, line) for every import statement of the module at ``path``,
    relative ones resolved; ``from X import name`` counts as an import of ``X.name`` where that
    is a module, else of ``X``."""
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.append((sub if is_module(sub) else base, node.lineno))
    return out


def sources(*folders: str) -> list[Path]:
    return sorted(p for folder in folders for p in (REPO / folder).rglob("*.py"))


def arrows(*folders: str) -> list[tuple[str, str, str]]:
    """(importing module's file:line, importing module, imported module) of every import in
    ``folders``."""
    return [(f"{path.relative_to(REPO)}:{line}", module_name(path), target)
            for path in sources(*folders) for target, line in dict.fromkeys(imports(path))]


def backend_unit(name: str) -> str | None:
    """The package or top-level module of backend/ that module ``name`` belongs to ("" for the
    backend package itself, None outside backend)."""
    parts = name.split(".")
    if parts[:2] != [PACKAGE, "backend"]:
        return None
    return parts[2] if len(parts) > 2 else ""


def within(name: str, *prefixes: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_every_backend_import_runs_down_the_layers():
    known = {p.stem if p.is_file() else p.name for p in (REPO / "backend").iterdir()
             if (p.suffix == ".py" and p.name != "__init__.py") or (p / "__init__.py").is_file()}
    assert known <= set(RANK), f"not in the layer table: {sorted(known - set(RANK))}"
    up = []
    for where, source, target in arrows("backend"):
        a, b = backend_unit(source), backend_unit(target)
        if b is None or a == b or a == "":       # outside backend; within one unit; the public API
            continue
        if b == "" or RANK[a] >= RANK[b]:
            side = ", peers of one layer" if RANK.get(a) == RANK.get(b) else ""
            up.append(f"{where}: {source} imports {target} ({a} -> {b or 'the backend package'}{side})")
    assert not up, "imports that do not run down the layers " + " > ".join("/".join(layer) for layer in LAYERS) \
        + ":\n" + "\n".join(up)


def test_backend_imports_neither_the_addon_nor_the_tests_nor_the_oracles():
    test_names = {p.stem if p.is_file() else p.name for p in (REPO / "tests").iterdir()
                  if p.suffix == ".py" or p.is_dir()} | {"tests"}
    bad = [f"{where}: imports {target}" for where, _, target in arrows("backend")
           if within(target, f"{PACKAGE}.addon", f"{PACKAGE}.tests", f"{PACKAGE}.oracles")
           or target.split(".")[0] in test_names]
    assert not bad, "\n".join(bad)


def test_the_addon_imports_the_backend_relatively_and_never_the_experiments():
    found = arrows("addon")
    assert any(within(target, f"{PACKAGE}.backend") for _, _, target in found)
    absolute = []
    for path in sources("addon"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            absolute += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names if within(n, PACKAGE)]
    assert not absolute, "inside Blender the package has another name; import it relatively:\n" + "\n".join(absolute)
    bad = [f"{where}: imports {target}" for where, _, target in found
           if within(target, f"{PACKAGE}.experiments", f"{PACKAGE}.oracles")]
    assert not bad, "\n".join(bad)


def test_only_the_command_line_imports_the_experiments():
    bad = [f"{where}: imports {target}" for where, source, target in arrows("backend")
           if within(target, f"{PACKAGE}.experiments") and not within(source, f"{PACKAGE}.backend.cli")]
    assert not bad, "\n".join(bad)
    bad = [f"{where}: imports {target}" for where, _, target in arrows("experiments")
           if within(target, f"{PACKAGE}.backend.cli")]
    assert not bad, "the experiments are below the command line:\n" + "\n".join(bad)


def test_the_oracles_share_no_code_with_the_model():
    """The tracer imports nothing of the project and the raw camera only the tracer, so an
    agreement with the model means something."""
    for name, allowed in (("mc_tracer", ()), ("raw_camera", (f"{PACKAGE}.oracles.mc_tracer",))):
        path = REPO / "oracles" / f"{name}.py"
        bad = [f"{path.relative_to(REPO)}:{line}: imports {target}" for target, line in imports(path)
               if within(target, PACKAGE) and target not in allowed]
        assert not bad, "\n".join(bad)


def test_few_modules_directly_under_backend():
    loose = sorted(p.name for p in (REPO / "backend").glob("*.py") if p.name != "__init__.py")
    assert len(loose) <= MAX_TOP_LEVEL_MODULES, f"{len(loose)} modules directly under backend/: {loose}"


def test_no_module_or_function_too_long():
    files = sources("backend", "addon", "experiments")
    long_modules = [f"{p.relative_to(REPO)}: {n} lines" for p in files
                    if (n := code_metrics.module_lines(p)) > MAX_MODULE_LINES]
    long_functions = [f"{p.relative_to(REPO)}:{line} {name}: {n} lines" for p in files
                      for n, name, line in code_metrics.function_lengths(p) if n > MAX_FUNCTION_LINES]
    assert not long_modules and not long_functions, \
        (f"modules over {MAX_MODULE_LINES} lines:\n" + "\n".join(long_modules)
         + f"\nfunctions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long_functions))
