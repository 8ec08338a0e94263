"""Helpers of the reliability tests: a small three-camera scene (8³ voxels, 20² pixels,
so a reconstruction on CSR takes well under a second), snapshots of folders, the CLI in
a subprocess."""
import contextlib
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import scenes

RECON_SET = ("recon.npy", "recon.vdb", "report.json", "cost.png", "mip.png", "checkpoint.npz")


def scene_dict(yaw_b=30.0, **recon):
    d = scenes.scene(scenes.single_lens("a", pixels=20, pitch=0.1, k=3),
                     scenes.single_lens("b", pixels=20, pitch=0.1, k=3, yaw=yaw_b),
                     scenes.single_lens("c", pixels=20, pitch=0.1, k=3, yaw=-30), shape=(8, 8, 8), voxel=5.0)
    d["reconstruction"] = recon or {"iterations": 8, "beta": 1e-6}
    return d


def digest(folder, names) -> dict:
    """{name: sha256} of the files of ``names`` present in ``folder``."""
    folder = Path(folder)
    return {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in names if (folder / n).is_file()}


def tree(folder) -> dict:
    """{relative path: bytes} of every file under ``folder`` (a byte-for-byte snapshot)."""
    folder = Path(folder)
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def visible_tree(folder) -> dict:
    """``tree`` without the hidden bookkeeping (lock, staging, journal)."""
    return {k: v for k, v in tree(folder).items() if not any(part.startswith(".") for part in k.split("/"))}


def env():
    import flame_tomography
    root = str(Path(flame_tomography.__file__).resolve().parent.parent)
    return os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
                         "PYTHONUNBUFFERED": "1"}


def cli(*args, timeout=120, **kw):
    """``python -m flame_tomography ARGS`` in a subprocess; (returncode, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "flame_tomography", *map(str, args)], capture_output=True, text=True,
                       env=env() | kw.pop("extra_env", {}), timeout=timeout, **kw)
    return p.returncode, p.stdout, p.stderr


def report(folder) -> dict:
    return json.loads((Path(folder) / "report.json").read_text())


def errors_only(stderr: str) -> str:
    """stderr without the set-up warnings the test scene's side cameras get (they miss part
    of the volume): what is left is the one error line."""
    return "".join(line for line in stderr.splitlines(keepends=True) if not line.startswith("warning: "))


@contextlib.contextmanager
def system_change(do: list, undo: list, what: str):
    """Run ``do`` for the block and ``undo`` after it; the test is skipped where ``do`` is not
    allowed (``what``: the skip's reason)."""
    p = subprocess.run(do, capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"{what} ({p.stderr.strip() or p.returncode})")
    try:
        yield
    finally:
        subprocess.run(undo, capture_output=True)


@contextlib.contextmanager
def tmpfs(path, size="1m", *options):
    """A tmpfs of ``size`` mounted at ``path`` (``"ro"`` among ``options``: read-only) for the
    block; the test is skipped where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    opts = ",".join([f"size={size}", *options])
    with system_change(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], ["umount", "-l", str(path)],
                       "cannot mount a tmpfs here"):
        yield path
