"""Files: images through OpenImageIO (EXR, TIFF, PNG), volumes as .npy or OpenVDB."""
from __future__ import annotations

import importlib.util
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np


class FileFormatError(ValueError):
    """A file that cannot be read as what was asked for (the message names it)."""


def _oiio():
    try:
        import OpenImageIO as oiio
    except ImportError:
        _expose_blender_bundled_modules()
        try:
            import OpenImageIO as oiio
        except ImportError:
            raise FileFormatError("reading and writing images needs OpenImageIO: "
                                  "pip install openimageio (Blender bundles it)") from None
    return oiio


def _expose_blender_bundled_modules():
    """The bpy wheel bundles openvdb/OpenImageIO bindings under its own site-packages;
    find that folder without importing bpy (what bpy.utils.expose_bundled_modules adds)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        return
    root = Path(spec.origin).parent
    for cand in root.glob("*/python/lib/python{}.{}/site-packages".format(*sys.version_info[:2])):
        if str(cand) not in sys.path:
            sys.path.append(str(cand))


class OutputError(FileFormatError):
    """A file that could not be written (disk full, no permission, ...) or a folder that
    cannot take a run's outputs; ``path`` and ``reason`` say which and why."""

    def __init__(self, message: str, path=None, reason: str | None = None):
        super().__init__(message)
        self.path, self.reason = path, reason or message


def atomic_write(path: Path, write):
    """Write through a temporary file in the same folder, then rename: a crash never
    leaves a half-written file in place of a good one.  A failed or empty write is an
    ``OutputError`` naming ``path`` and the reason; ``path`` is then unchanged."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=path.suffix)
        os.close(fd)
        write(Path(tmp))
        if os.path.getsize(tmp) == 0:
            raise OutputError(f"{path}: written as an empty file (disk full?)", path,
                              "written as an empty file: disk full?")
        with open(tmp, "rb") as fh:      # on disk (a full disk shows here) before the rename
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except OSError as e:
        reason = e.strerror or str(e)
        raise OutputError(f"{path}: cannot write ({reason})", path, reason) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


# -- images ----------------------------------------------------------------------

def write_image(path, image: np.ndarray):
    """EXR/TIFF: float32, one channel, exact.  PNG: 16-bit preview scaled to the maximum."""
    oiio = _oiio()
    path = Path(path)
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[:, :, None]            # OpenImageIO wants (rows, cols, channels)
    rows, cols, ch = img.shape
    ext = path.suffix.lower()
    data: np.ndarray
    if ext == ".png":
        peak = float(img.max()) if img.size and img.max() > 0 else 1.0
        data, fmt = np.clip(img / peak * 65535 + 0.5, 0, 65535).astype(np.uint16), "uint16"
    elif ext in (".exr", ".tif", ".tiff"):
        data, fmt = img, "float"
    else:
        raise FileFormatError(f"{path}: unsupported image extension {ext!r}; use .exr, .tif or .png")

    def write(tmp: Path):
        out = oiio.ImageOutput.create(str(path))
        if out is None:
            raise FileFormatError(f"{path}: OpenImageIO cannot write this format: {oiio.geterror()}")
        spec = oiio.ImageSpec(cols, rows, ch, fmt)
        if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(data)) \
                or out.close() is False:        # a full disk may only show when the file is closed
            reason = " ".join(str(out.geterror()).split()) or "write failed"
            raise OutputError(f"{path}: cannot write ({reason})", path, reason)

    atomic_write(path, write)


def read_image(path, channel: int | None = None) -> np.ndarray:
    """(rows, cols) float32.  Multi-channel files: ``channel`` picks one, else their mean.
    Integer formats are read in their stored units (0..max), not normalized."""
    oiio = _oiio()
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"image file {str(path)!r} does not exist")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise FileFormatError(f"{path}: not a readable image ({oiio.geterror()})")
    spec = inp.spec()
    data = inp.read_image(spec.format)
    inp.close()
    if data is None:
        raise FileFormatError(f"{path}: could not read pixels")
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[:, :, None]
    arr = data.astype(np.float32)
    if channel is not None:
        if channel >= arr.shape[2]:
            raise FileFormatError(f"{path}: has {arr.shape[2]} channel(s), channel {channel} requested")
        return arr[:, :, channel]
    return arr.mean(axis=2) if arr.shape[2] > 1 else arr[:, :, 0]


# -- volumes ---------------------------------------------------------------------

def openvdb_module():
    """The openvdb bindings (Blender 4.4+ / bpy wheel), pyopenvdb (Blender 4.2/4.3), or None."""
    for name in ("openvdb", "pyopenvdb"):
        try:
            return __import__(name)
        except ImportError:
            pass
    _expose_blender_bundled_modules()
    try:
        import openvdb
        return openvdb
    except ImportError:
        return None


def write_vdb(path, volume: np.ndarray, voxel_size, center, grid_name: str = "emission"):
    """A float fog-volume grid whose index-to-world transform is in mm, so voxel (i, j, k)
    lands at ``center + (idx - (shape-1)/2) * voxel_size``.  Returns False (and writes
    nothing) when no OpenVDB module is available."""
    vdb = openvdb_module()
    if vdb is None:
        return False
    vol = np.ascontiguousarray(volume, dtype=np.float32)
    grid = vdb.FloatGrid()
    grid.copyFromArray(vol)
    grid.name = grid_name
    grid.gridClass = vdb.GridClass.FOG_VOLUME
    vs = np.asarray(voxel_size, float)
    origin = np.asarray(center, float) - (np.asarray(vol.shape) - 1) / 2.0 * vs
    m = np.diag([vs[0], vs[1], vs[2], 1.0])
    m[3, :3] = origin          # OpenVDB matrices are row-vector convention
    grid.transform = vdb.createLinearTransform(m.tolist())
    atomic_write(Path(path), lambda tmp: vdb.write(str(tmp), grids=[grid]))
    return True


def read_vdb(path, grid_name: str | None = None):
    """(array, voxel_size, center) of a float grid (the named one, else the first)."""
    vdb = openvdb_module()
    if vdb is None:
        raise FileFormatError(f"{path}: reading .vdb needs the openvdb module (bundled with Blender 4.4+)")
    grids = vdb.readAllGridMetadata(str(path))
    names = [g.name for g in grids]
    name = grid_name or (names[0] if names else None)
    if name not in names:
        raise FileFormatError(f"{path}: no grid {grid_name!r}; grids: {names}")
    grid = vdb.read(str(path), name)
    (i0, j0, k0), (i1, j1, k1) = grid.evalActiveVoxelBoundingBox()
    shape = (i1 - i0 + 1, j1 - j0 + 1, k1 - k0 + 1)
    arr = np.zeros(shape, dtype=np.float32)
    grid.copyToArray(arr, ijk=(i0, j0, k0))
    vs = np.asarray(grid.transform.voxelSize())
    first = np.asarray(grid.transform.indexToWorld((i0, j0, k0)))
    center = first + (np.asarray(shape) - 1) / 2.0 * vs
    return arr, tuple(vs), tuple(center)


def read_volume(path) -> np.ndarray:
    """A volume file (.npy or .vdb) as float64, checked for NaN/inf and emptiness."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"volume file {str(path)!r} does not exist")
    if path.suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as e:
            raise FileFormatError(f"{path}: not a readable .npy file ({e})") from None
    elif path.suffix == ".vdb":
        arr = read_vdb(path)[0]
    else:
        raise FileFormatError(f"{path}: unsupported volume extension; use .npy or .vdb")
    if arr.ndim != 3 or arr.size == 0:
        raise FileFormatError(f"{path}: expected a non-empty 3-D array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise FileFormatError(f"{path}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FileFormatError(f"{path}: {int(bad.sum())} NaN/inf voxel(s), first at index {idx}")
    return arr


def write_json(path, data):
    atomic_write(Path(path), lambda tmp: tmp.write_text(json.dumps(data, indent=2)))


def write_npy(path, array: np.ndarray):
    """``array`` as .npy, written atomically."""
    def save(tmp: Path):
        with open(tmp, "wb") as fh:
            np.save(fh, array)
    atomic_write(Path(path), save)


def write_figure(path, figure, dpi: int = 110):
    """A matplotlib figure as PNG, written atomically."""
    atomic_write(Path(path), lambda tmp: figure.savefig(tmp, format="png", dpi=dpi))
