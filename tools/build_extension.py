#!/usr/bin/env python3
"""Build the Blender extension: one zip per platform and Python ABI, with pyopencl bundled.

    python tools/build_extension.py                 # download wheels, validate, build dist/*.zip
    python tools/build_extension.py --abi cp313     # only the Blender 5.1+ zips
    python tools/build_extension.py --no-download   # no wheels: one zip for every platform and Blender
    python tools/build_extension.py --validate-only

Blender 4.2 to 5.0 run Python 3.11, Blender 5.1 and later Python 3.13; a compiled
wheel works with one of them, and Blender refuses an extension whose wheels do not
match its Python.  So for each ABI (``ABIS``):

1. ``pip download --only-binary=:all: --python-version X.Y --abi cpXY`` pyopencl, scipy, OpenCV
   and their dependencies for linux-x64, windows-x64 and macos-arm64 into
   ``wheels/<abi>/`` (not numpy: Blender ships it), plus, on Linux, the PoCL CPU
   OpenCL runtime (``pocl-binary-distribution``, ~58 MB; ``--no-pocl`` leaves it out),
   so the extension has an OpenCL device even without a GPU driver.
2. Write them under ``wheels`` into ``blender_manifest.toml``, with the Blender range
   of that ABI as ``blender_version_min``/``blender_version_max`` (the file is
   restored afterwards, whatever happens).
3. Validate the manifest and ``build --split-platforms`` with Blender's own
   extension tool: ``blender --command extension ...`` when a ``blender`` binary is
   on PATH (or in ``$BLENDER``), else ``blender_ext.py`` from the ``bpy`` wheel
   (``$BLENDER_EXT`` overrides the path); the zips are named
   ``flame_tomography-<version>-<abi>-<platform>.zip``.
4. Check that no zip holds the experiments, tools, tests, oracles or docs (the manifest's
   ``paths_exclude_pattern`` leaves them out; the add-on needs none of them), and that each
   holds every file of the add-on, the backend (all its sub-packages), the kernels and the
   sample scenes.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "blender_manifest.toml"

# Blender platform -> pip --platform tags
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_12_0_arm64"],   # scipy's arm64 wheels want macOS 12
}
# Python ABI -> its Python and the Blender versions of its zips (blender_version_max: the
# first version not supported; the last one, the newest Blender the tests ran on, + 1)
ABIS = {
    "cp311": {"python": "3.11", "blender_version_min": "4.2.0", "blender_version_max": "5.1.0",
              "requirements": ["opencv-python-headless<4.12"]},    # 4.12+ is built for numpy 2 only
    "cp313": {"python": "3.13", "blender_version_min": "5.1.0", "blender_version_max": "5.3.0",
              "requirements": ["opencv-python-headless>=4.10"]},
}
# mako: pyopencl's array reductions; scipy: the assembled matrices (the host path where no OpenCL device
# works, and the fast path for small set-ups); OpenCV (per ABI, above): Calibrate Cameras finds the target's corners
REQUIREMENTS = ["pyopencl", "mako", "scipy"]
EXTRA = {"linux-x64": ["pocl-binary-distribution"]}     # an OpenCL CPU device without drivers
SKIP = ("numpy",)                                        # Blender ships numpy
NOT_SHIPPED = ("experiments/", "tools/", "tests/", "oracles/", "docs/")   # folders the zip must not contain
# what the add-on runs from: every file of these folders (each sub-package of backend/ and
# addon/ included) must be in the zip
SHIPPED = ("addon", "backend", "kernels", "sample_scenes")


class BuildError(RuntimeError):
    pass


# -----------------------------------------------------------------------------
# Blender's extension tool

def extension_command() -> list[str]:
    """The command prefix that runs Blender's extension CLI (``validate``, ``build``)."""
    bpy = sys.modules.get("bpy")
    inside = getattr(getattr(bpy, "app", None), "binary_path", "") if bpy is not None else ""
    blender = os.environ.get("BLENDER") or inside or shutil.which("blender")
    if os.environ.get("BLENDER_EXT"):
        return [sys.executable, os.environ["BLENDER_EXT"]]
    if blender and not os.environ.get("FLAMETOMO_USE_BPY_WHEEL"):
        return [blender, "--factory-startup", "--command", "extension"]
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.origin:
        for cand in sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py")):
            return [sys.executable, str(cand)]
    raise BuildError("Blender's extension tool not found: put `blender` on PATH (or set $BLENDER), "
                     "or pip install bpy, or set $BLENDER_EXT to .../bl_pkg/cli/blender_ext.py")


def _run(cmd, **kw):
    print("+", " ".join(str(c) for c in cmd), flush=True)
    proc = subprocess.run([str(c) for c in cmd], text=True, capture_output=True, **kw)
    out = (proc.stdout or "") + (proc.stderr or "")
    if out.strip():
        print(out.strip())
    if proc.returncode != 0:
        raise BuildError(f"command failed ({proc.returncode}): {' '.join(str(c) for c in cmd)}\n{out}")
    return out


# -----------------------------------------------------------------------------
# Wheels

def download_wheels(wheels_dir: Path, platforms, pocl=True, abi="cp311") -> list[Path]:
    """pip-download the requirements for each platform, for the Python of ``abi``; returns
    the wheels (numpy removed)."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    for old in wheels_dir.glob("*.whl"):       # no stale versions
        old.unlink()
    for platform in platforms:
        tags = PLATFORMS[platform]
        common = [sys.executable, "-m", "pip", "download", "--only-binary=:all:",
                  "--python-version", ABIS[abi]["python"], "--implementation", "cp",
                  "--abi", abi, "--abi", "abi3", "--abi", "none",
                  "--dest", wheels_dir, "--disable-pip-version-check", "--quiet"]
        for tag in tags:
            common += ["--platform", tag]
        _run(common + REQUIREMENTS + ABIS[abi]["requirements"])
        if pocl:
            for extra in EXTRA.get(platform, []):
                _run(common + ["--no-deps", extra])
    for skip in SKIP:
        for whl in wheels_dir.glob(f"{skip}-*.whl"):
            whl.unlink()
    return sorted(wheels_dir.glob("*.whl"))


def _platform_of(tag: str) -> set[str]:
    """Blender platforms a wheel's platform tag runs on."""
    out = set()
    if tag == "any":
        return set(PLATFORMS)
    if "linux" in tag and "x86_64" in tag:
        out.add("linux-x64")
    if "win_amd64" in tag:
        out.add("windows-x64")
    if "macosx" in tag and ("arm64" in tag or "universal2" in tag):
        out.add("macos-arm64")
    return out


def wheels_for(wheels, platforms) -> list[Path]:
    """The wheels that belong to the chosen platforms (pure-Python ones always)."""
    return [w for w in wheels if _platform_of(w.stem.split("-")[-1]) & set(platforms)]


def manifest_with_wheels(text: str, wheel_paths, versions: dict | None = None, platforms=None) -> str:
    """The manifest text with a ``wheels = [...]`` list (before the first table); with
    ``versions`` ({"blender_version_min": ..., "blender_version_max": ...}) that range, with
    ``platforms`` only those platforms."""
    text = re.sub(r"(?ms)^wheels\s*=\s*\[.*?\]\s*\n", "", text)
    if platforms is not None:
        line = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]"
        text, n = re.subn(r"(?m)^platforms\s*=.*$", line, text)
        if not n:
            raise BuildError("blender_manifest.toml has no platforms line to set")
    for key, value in (versions or {}).items():
        if not key.startswith("blender_version_"):
            continue
        line = f'{key} = "{value}"'
        text, n = re.subn(rf"(?m)^{key}\s*=.*$", line, text)
        if not n:
            raise BuildError(f"blender_manifest.toml has no {key} line to set")
    if not wheel_paths:
        return text
    block = "wheels = [\n" + "".join(f'  "{p}",\n' for p in wheel_paths) + "]\n\n"
    m = re.search(r"(?m)^\[", text)
    return text[:m.start()] + block + text[m.start():] if m else text + "\n" + block


# -----------------------------------------------------------------------------

def shipped_files(source: Path) -> list[str]:
    """The files of ``source`` the zip must hold: the package's ``__init__.py`` and every file
    under ``SHIPPED`` (no caches, no hidden files), as zip names."""
    source = Path(source)
    out = ["__init__.py"]
    for folder in SHIPPED:
        for p in sorted((source / folder).rglob("*")):
            rel = p.relative_to(source)
            if p.is_file() and p.suffix != ".pyc" and not any(part == "__pycache__" or part.startswith(".")
                                                               for part in rel.parts):
                out.append(rel.as_posix())
    return out


def check_zip(path: Path, source: Path | None = None) -> None:
    """Raise if the zip holds files of a folder that is not shipped (``NOT_SHIPPED``), or,
    given the ``source`` tree it was built from, lacks a file the add-on runs from
    (``shipped_files``: a new sub-package the manifest's patterns left out, say)."""
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    shipped = sorted(n for n in names if n.startswith(NOT_SHIPPED))
    if shipped:
        raise BuildError(f"{path} contains {len(shipped)} file(s) that are not shipped, e.g. {shipped[0]}; "
                         "check paths_exclude_pattern in blender_manifest.toml")
    missing = [n for n in shipped_files(source) if n not in names] if source is not None else []
    if missing:
        raise BuildError(f"{path} lacks {len(missing)} file(s) the add-on needs, e.g. {missing[0]}; "
                         "check paths_exclude_pattern in blender_manifest.toml")


def validate(source=ROOT):
    return _run(extension_command() + ["validate", source])


def _build_one(source: Path, out_dir: Path, wheels, split: bool, versions: dict | None = None,
               platforms=None) -> list[Path]:
    """One ``build`` with ``wheels`` listed (and the Blender range ``versions``, the
    ``platforms``) in the manifest, restored afterwards; returns the new zips."""
    manifest = source / "blender_manifest.toml"
    original = manifest.read_text()
    before = set(out_dir.glob("*.zip"))
    try:
        try:
            rel = ["./" + w.resolve().relative_to(source.resolve()).as_posix() for w in wheels]
        except ValueError:
            raise BuildError(f"the wheels must lie inside the source folder {source} (the manifest names them "
                             f"relative to it); choose a --wheels-dir there") from None
        manifest.write_text(manifest_with_wheels(original, rel, versions, platforms))
        validate(source)
        cmd = extension_command() + ["build", "--source-dir", source, "--output-dir", out_dir]
        if split and wheels:
            cmd.append("--split-platforms")
        _run(cmd)
    finally:
        manifest.write_text(original)
    return sorted(set(out_dir.glob("*.zip")) - before) or sorted(out_dir.glob("*.zip"))


def _abi_name(zip_path: Path, abi: str) -> str:
    """``id-version-platform.zip`` -> ``id-version-abi-platform.zip`` (``id-version-abi.zip``
    for a zip of every platform)."""
    stem = zip_path.stem
    for platform in PLATFORMS:
        tag = platform.replace("-", "_")
        if stem.endswith("-" + tag):
            return f"{stem[:-len(tag) - 1]}-{abi}-{tag}.zip"
    return f"{stem}-{abi}.zip"


def build(out_dir=None, download=True, split=True, platforms=None, pocl=True, wheels_dir=None,
          source=ROOT, local_wheels=None, abis=None) -> list[Path]:
    """Build the extension zip(s) into ``out_dir``; returns their paths.

    Per Python ABI (``abis``, default all of ``ABIS``): its wheels (downloaded into
    ``wheels/<abi>/``, or ``local_wheels[abi]`` when ``local_wheels`` is a dict) and its
    Blender range, zips named with the ABI.  ``local_wheels`` as a list: one build bundling
    those files (copied into the source's wheels/ folder) with the manifest's own range;
    ``download=False``: one build without wheels (every platform, every Blender)."""
    source = Path(source)
    out_dir = Path(out_dir or source / "dist").resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    platforms = list(platforms or PLATFORMS)
    wheels_dir = Path(wheels_dir or source / "wheels")

    def copied(files, folder):
        folder.mkdir(parents=True, exist_ok=True)
        out = []
        for whl in map(Path, files):
            dest = folder / whl.name
            if whl.resolve() != dest.resolve():
                shutil.copy2(whl, dest)
            out.append(dest)
        return out

    if (local_wheels is not None and not isinstance(local_wheels, dict)) or (not download and not local_wheels):
        wheels = copied(local_wheels or [], wheels_dir)
        zips = _build_one(source, out_dir, wheels, split, platforms=platforms if wheels else None)
    else:
        zips = []
        for abi in abis or (list(local_wheels) if isinstance(local_wheels, dict) else list(ABIS)):
            if isinstance(local_wheels, dict):
                wheels = wheels_for(copied(local_wheels.get(abi, []), wheels_dir / abi), platforms)
            else:
                wheels = wheels_for(download_wheels(wheels_dir / abi, platforms, pocl=pocl, abi=abi), platforms)
                if not pocl:
                    wheels = [w for w in wheels if not w.name.startswith("pocl_binary_distribution")]
            with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
                for z in _build_one(source, Path(tmp), wheels, split, ABIS[abi], platforms):
                    dest = out_dir / _abi_name(z, abi)
                    os.replace(z, dest)
                    zips.append(dest)
    for z in zips:
        check_zip(z, source)
        print(f"built {z} ({z.stat().st_size / 1e6:.1f} MB)")
    return zips


DOCS = Path(__file__).resolve().parents[1] / "docs" / "blender.md"


def update_docs_sizes(zips, docs: Path = DOCS) -> None:
    """Rewrite the size column of the docs' table of zips (``| `name.zip` | Blender | size |``)
    from the zips just built; rows of zips not built keep their size."""
    sizes = {Path(z).name: Path(z).stat().st_size for z in zips}
    lines = docs.read_text().splitlines(keepends=True)
    for i, line in enumerate(lines):
        m = re.match(r"\| `([^`]+\.zip)` \| ([^|]+) \| [^|]+ \|\s*$", line)
        if m and m.group(1) in sizes:
            lines[i] = f"| `{m.group(1)}` | {m.group(2).strip()} | {sizes[m.group(1)] / 1e6:.1f} MB |\n"
    docs.write_text("".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="output folder (default: dist/)")
    p.add_argument("--no-download", action="store_true", help="no wheels (pyopencl must come from elsewhere)")
    p.add_argument("--no-pocl", action="store_true", help="leave the PoCL CPU runtime out of the Linux zip")
    p.add_argument("--no-split", action="store_true", help="one zip for all platforms")
    p.add_argument("--platform", action="append", choices=sorted(PLATFORMS), help="only these (repeatable)")
    p.add_argument("--abi", action="append", choices=sorted(ABIS),
                   help="only the zips of this Python ABI (repeatable): cp311 for Blender 4.2-5.0, cp313 for 5.1+")
    p.add_argument("--wheels-dir", default=None, help="where wheels go (default: wheels/)")
    p.add_argument("--wheel", action="append", default=[], metavar="FILE.whl",
                   help="bundle this local wheel instead of downloading (repeatable)")
    p.add_argument("--validate-only", action="store_true", help="validate the manifest and stop")
    p.add_argument("--update-docs", action="store_true",
                   help="write the built zips' sizes into docs/blender.md's table of zips")
    args = p.parse_args(argv)
    try:
        if args.validate_only:
            validate()
            return 0
        zips = build(args.out, download=not args.no_download, split=not args.no_split, platforms=args.platform,
                     pocl=not args.no_pocl, wheels_dir=args.wheels_dir, local_wheels=args.wheel or None,
                     abis=args.abi)
        if args.update_docs:
            update_docs_sizes(zips)
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
