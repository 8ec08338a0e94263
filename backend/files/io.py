"""Files: images through OpenImageIO (EXR, TIFF, PNG), volumes as .npy or OpenVDB."""
from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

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


def _regular_file(path: Path, what: str) -> Path:
    """``path`` if it is a regular file (after links), else a FileFormatError saying what it is."""
    if not path.exists():
        raise FileFormatError(f"{what} {str(path)!r} does not exist")
    if path.is_dir():
        raise FileFormatError(f"{what} {str(path)!r} is a folder, not a file")
    if not path.is_file():
        raise FileFormatError(f"{what} {str(path)!r} is not a regular file")
    return path


def _is_alpha(name: str, index: int, alpha_index: int) -> bool:
    return index == alpha_index or name.split(".")[-1].upper() in ("A", "ALPHA")


@contextlib.contextmanager
def library_stderr():
    """Catch what the image libraries under OpenImageIO (OpenEXR, libpng, libtiff) print
    straight to file descriptor 2, beside OpenImageIO's own error mechanism: it would
    reach the user as raw lines after our one-line error.  Yields a list that holds the
    caught text (stripped) once the block ends; where fd 2 cannot be redirected (closed),
    nothing is caught.  fd 2 is the process's: one capture at a time (``_STDERR_LOCK``), so
    that two threads reading images never restore each other's redirection."""
    caught: list[str] = []
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):
            yield caught
            return
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield caught
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                caught.append(tmp.read().decode("utf-8", "replace").strip())


_STDERR_LOCK = threading.RLock()


def _reason(*texts) -> str:
    """One line of the distinct non-empty lines of the libraries' messages."""
    lines: list[str] = []
    for t in texts:
        for line in str(t or "").splitlines():
            line = " ".join(line.split())
            if line and line not in lines:
                lines.append(line)
    return "; ".join(lines)


def open_image(path) -> tuple[Path, Any]:
    """``(path, ImageInput)`` of an image file, or one line naming the file that cannot be
    read; the caller closes the input."""
    oiio = _oiio()
    path = _regular_file(Path(path), "image file")
    with library_stderr() as printed:
        inp = oiio.ImageInput.open(str(path))
    if inp is None:
        reason = _reason(oiio.geterror(), *printed)
        raise FileFormatError(f"{path}: not a readable image ({reason or 'unknown format'}); "
                              f"an empty, truncated or damaged file, or not an EXR, TIFF or PNG")
    return path, inp


def image_pages(path) -> int:
    """The number of pages (OpenImageIO subimages) of an image file: a multi-page TIFF's frames."""
    path, inp = open_image(path)
    try:
        n = 1
        while inp.seek_subimage(n, 0):
            n += 1
        return n
    finally:
        inp.close()


def read_image(path, channel: int | str | None = None, colour_default: str | None = None,
               page: int = 0) -> np.ndarray:
    """(rows, cols) float32 of one channel; integer formats in their stored units (0..max).

    An image with one colour channel (a grey image, with or without alpha) gives that
    channel.  Several colour channels (RGB, RGBA) need ``channel``: a name ("R", "G",
    "B", matched against the file's channel names, a layer prefix such as "emission.R"
    allowed) or a 0-based index; ``colour_default`` is the name used for them when
    ``channel`` is None (the colour of a Bayer raw stored as RGB).  Alpha is never a
    measurement: asking for it, or an image with alpha only, is an error naming the file.
    ``page``: the page (subimage, from 0) of a multi-page file."""
    path, inp = open_image(path)
    try:
        if page and not inp.seek_subimage(page, 0):
            raise FileFormatError(f"{path}: has no page {page} (it has {image_pages(path)}, numbered from 0)")
        spec = inp.spec()
        names = [str(n) for n in spec.channelnames] or [f"channel {i}" for i in range(spec.nchannels)]
        colour = [i for i, n in enumerate(names) if not _is_alpha(n, i, spec.alpha_channel)]
        if channel is None and len(colour) > 1:
            channel = colour_default
        index = _channel_index(path, names, colour, channel)
        with library_stderr() as printed:
            data = inp.read_image(page, 0, index, index + 1, spec.format)
        # a truncated TIFF gives an array of garbage with the error set: the error decides
        failed = data is None or inp.has_error
        reason = _reason(inp.geterror(), _oiio().geterror(), *printed) if failed else ""
    finally:
        inp.close()
    if failed:
        raise FileFormatError(f"{path}: truncated or damaged: its pixels cannot be read"
                              + (f" ({reason})" if reason else "") + "; write or copy the file again, whole")
    data = np.asarray(data)
    return (data[:, :, 0] if data.ndim == 3 else data).astype(np.float32)


def integer_bits(path) -> int | None:
    """The bits per value of an integer image file (8, 16, 32), None for a float file."""
    path, inp = open_image(path)
    try:
        fmt = str(inp.spec().format)
    finally:
        inp.close()
    bits = {"uint8": 8, "int8": 8, "uint16": 16, "int16": 16, "uint32": 32, "int32": 32}
    return bits.get(fmt)


def _channel_index(path: Path, names: list[str], colour: list[int], channel: int | str | None) -> int:
    """The index of the channel to read (see ``read_image``)."""
    listed = ", ".join(names)
    if channel is None:
        if len(colour) == 1:
            return colour[0]
        if not colour:
            raise FileFormatError(f"{path}: no colour channel (channels: {listed}); alpha is never a measurement")
        raise FileFormatError(f"{path}: {len(colour)} colour channels ({listed}) and no channel chosen: "
                              f"set [camera.measurement] channel = \"R\", \"G\" or \"B\" (or bayer), or save "
                              f"a one-channel image (alpha is never used)")
    if isinstance(channel, str):
        wanted = channel.upper()
        matches = [i for i, n in enumerate(names) if n.split(".")[-1].upper() == wanted]
        if not matches:
            raise FileFormatError(f"{path}: no channel {channel!r} (channels: {listed})")
        if len(matches) > 1:
            raise FileFormatError(f"{path}: channel {channel!r} is ambiguous (channels: {listed})")
        index = matches[0]
    else:
        index = int(channel)
        if not 0 <= index < len(names):
            raise FileFormatError(f"{path}: has {len(names)} channel(s) ({listed}), channel {channel} requested")
    if index not in colour:
        raise FileFormatError(f"{path}: channel {names[index]!r} is the alpha channel; alpha is never a measurement")
    return index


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
    lands at ``center + (idx - (shape-1)/2) * voxel_size``.  Written with the openvdb module
    where there is one, else by ``vdb_file_bytes`` (no module needed: Blender 4.2/4.3
    have none); returns True."""
    vdb = openvdb_module()
    if vdb is None:
        vs = np.asarray(voxel_size, float)
        origin = np.asarray(center, float) - (np.asarray(np.shape(volume)) - 1) / 2.0 * vs
        data = vdb_file_bytes(volume, vs, origin, grid_name)
        atomic_write(Path(path), lambda tmp: tmp.write_bytes(data))
        return True
    return write_vdb_grids(path, {grid_name: volume}, voxel_size, center)


def write_vdb_grids(path, volumes: dict, voxel_size, center) -> bool:
    """Several float fog-volume grids (name -> array of one shape) in one VDB file, placed as
    ``write_vdb`` places one; needs the openvdb module (False, nothing written, without it)."""
    vdb = openvdb_module()
    if vdb is None:
        return False
    grids = []
    for name, volume in volumes.items():
        vol = np.ascontiguousarray(volume, dtype=np.float32)
        grid = vdb.FloatGrid()
        grid.copyFromArray(vol)
        grid.name = name
        grid.gridClass = vdb.GridClass.FOG_VOLUME
        vs = np.asarray(voxel_size, float)
        origin = np.asarray(center, float) - (np.asarray(vol.shape) - 1) / 2.0 * vs
        m = np.diag([vs[0], vs[1], vs[2], 1.0])
        m[3, :3] = origin          # OpenVDB matrices are row-vector convention
        grid.transform = vdb.createLinearTransform(m.tolist())
        grids.append(grid)
    atomic_write(Path(path), lambda tmp: vdb.write(str(tmp), grids=grids))
    return True


def vdb_file_bytes(volume: np.ndarray, voxel_size, origin, grid_name: str = "emission") -> bytes:
    """An OpenVDB file (format 224, uncompressed) of one float fog-volume grid, from numpy
    alone: index (i, j, k) of ``volume`` is voxel (i, j, k), at ``origin + idx * voxel_size``
    in the world (a ScaleTranslateMap); voxels that are not 0 are active.

    The layout is OpenVDB's ``Tree_float_5_4_3``: a root node with one 4096³ internal
    node at the origin, 128³ internal nodes below it, and 8³ leaves holding the values;
    leaves that are all 0 are left out.  Written as ``openvdb.write`` writes without
    compression: header, file metadata, one grid descriptor with its stream offsets, the
    grid's compression flags, metadata (``class``, ``name``), transform, topology (node
    masks, a flag byte and every value of each internal node) and buffers (each leaf's
    value mask, flag byte and 512 values)."""
    import struct
    import uuid

    vol = np.asarray(volume, dtype=np.float32)
    if vol.ndim != 3:
        raise ValueError(f"a VDB grid needs a 3-D array, got shape {vol.shape}")
    if max(vol.shape) > 4096:
        raise ValueError(f"volume of shape {vol.shape}: more than 4096 voxels along an axis")

    def string(text: str) -> bytes:
        b = text.encode()
        return struct.pack("<I", len(b)) + b

    def mask(bits: np.ndarray) -> bytes:                   # NodeMask: uint64 words, bit n of word n >> 6
        return np.packbits(bits.astype(np.uint8), bitorder="little").tobytes()

    all_values = b"\x06"                                    # NO_MASK_AND_ALL_VALS: every value follows
    nb = [-(-n // 8) for n in vol.shape]                    # leaves per axis
    padded = np.zeros([8 * n for n in nb], np.float32)
    padded[:vol.shape[0], :vol.shape[1], :vol.shape[2]] = vol
    leaves = padded.reshape(nb[0], 8, nb[1], 8, nb[2], 8).transpose(0, 2, 4, 1, 3, 5).reshape(*nb, 512)
    used = (leaves != 0).any(axis=3)                        # leaves with an active voxel

    topology, buffers = [], []
    node5_children = np.zeros(32 ** 3, bool)
    node4_parts = []
    for a in range(-(-nb[0] // 16)):                        # the 128³ nodes in index order (x, y, z)
        for b in range(-(-nb[1] // 16)):
            for c in range(-(-nb[2] // 16)):
                block = used[16 * a:16 * a + 16, 16 * b:16 * b + 16, 16 * c:16 * c + 16]
                if not block.any():
                    continue
                node5_children[(a << 10) + (b << 5) + c] = True
                children = np.zeros((16, 16, 16), bool)
                children[:block.shape[0], :block.shape[1], :block.shape[2]] = block
                part = [mask(children.ravel()), mask(np.zeros(4096, bool)), all_values,
                        np.zeros(4096, np.float32).tobytes()]
                for i, j, k in np.argwhere(children):       # leaves in index order
                    values = leaves[16 * a + i, 16 * b + j, 16 * c + k]
                    active = mask(values != 0)
                    part.append(active)
                    buffers += [active, all_values, values.tobytes()]
                node4_parts.append(b"".join(part))
    if node4_parts:
        topology = [struct.pack("<f", 0.0), struct.pack("<II", 0, 1), struct.pack("<iii", 0, 0, 0),
                    mask(node5_children), mask(np.zeros(32 ** 3, bool)), all_values,
                    np.zeros(32 ** 3, np.float32).tobytes(), *node4_parts]
    else:                                                    # an empty grid: a root without children
        topology = [struct.pack("<f", 0.0), struct.pack("<II", 0, 0)]

    grid_meta = [("class", "fog volume"), ("name", grid_name)]
    scale = np.asarray(voxel_size, float)                   # the map stores its derived values too
    transform = np.concatenate([np.asarray(origin, float), scale, np.abs(scale), 1.0 / scale, 1.0 / scale ** 2,
                                0.5 / scale]).astype("<f8").tobytes()
    head = b"".join([struct.pack("<q", 0x56444220), struct.pack("<III", 224, 10, 0), b"\x01",
                     str(uuid.uuid4()).encode(), struct.pack("<I", 0), struct.pack("<i", 1),
                     string(grid_name), string("Tree_float_5_4_3"), string("")])
    grid = b"".join([struct.pack("<I", 0),                  # compression: none
                     struct.pack("<I", len(grid_meta)),
                     *(string(k) + string("string") + string(v) for k, v in grid_meta),
                     string("ScaleTranslateMap"), transform,
                     struct.pack("<i", 1), *topology])       # the tree: one buffer per node
    grid_pos = len(head) + 24
    block_pos = grid_pos + len(grid)
    body = b"".join(buffers)
    return head + struct.pack("<qqq", grid_pos, block_pos, block_pos + len(body)) + grid + body


class FileFormatWarning(UserWarning):
    """A file used after a conversion the user should know of (a VDB resampled onto the
    scene's voxel grid)."""


SCALAR_GRID_TYPES = {"float": np.float32, "double": np.float64}


def read_vdb_block(path, grid_name: str | None = None):
    """(active block, centre of its first voxel, voxel size) of a scalar grid of a .vdb
    file (the named one, else the first), its transform checked to be axis aligned."""
    vdb = openvdb_module()
    path = _regular_file(Path(path), "volume file")
    if vdb is None:
        raise FileFormatError(f"{path}: reading .vdb needs the openvdb module (bundled with Blender 4.4+)")
    try:
        grids = vdb.readAllGridMetadata(str(path))
    except (OSError, RuntimeError, ValueError) as e:
        raise FileFormatError(f"{path}: not a readable OpenVDB file ({e})") from None
    names = [g.name for g in grids]
    if not names:
        raise FileFormatError(f"{path}: holds no grid")
    name = grid_name or names[0]
    if name not in names:
        raise FileFormatError(f"{path}: no grid {grid_name!r}; grids: {names}")
    try:
        grid = vdb.read(str(path), name)
    except (OSError, RuntimeError, ValueError) as e:
        raise FileFormatError(f"{path}: grid {name!r} cannot be read ({e})") from None
    dtype = SCALAR_GRID_TYPES.get(grid.valueTypeName)
    if dtype is None:
        raise FileFormatError(f"{path}: grid {name!r} holds {grid.valueTypeName} values; expected a float "
                              f"(fog volume) grid of emission")
    if grid.background != 0:
        raise FileFormatError(f"{path}: grid {name!r} has background value {grid.background:g} (a level set?); "
                              f"expected a fog volume of emission with background 0")
    transform = grid.transform
    if not transform.isLinear:
        raise FileFormatError(f"{path}: grid {name!r} has a {transform.typeName} (non-linear) transform; "
                              f"expected an axis-aligned voxel grid")
    origin = np.asarray(transform.indexToWorld((0, 0, 0)), float)
    axes = np.array([np.asarray(transform.indexToWorld(e), float) - origin
                     for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1))])        # row a: index axis a in world
    voxel = np.diag(axes).copy()
    off = axes - np.diag(voxel)
    if (voxel <= 0).any() or np.abs(off).max() > 1e-9 * np.abs(voxel).max():
        raise FileFormatError(f"{path}: grid {name!r} is rotated, sheared or mirrored (index axes in world: "
                              f"{np.round(axes, 6).tolist()}); expected voxel axes along world x, y, z")
    if grid.activeVoxelCount() == 0:
        raise FileFormatError(f"{path}: grid {name!r} has no active voxel (an empty volume)")
    (i0, j0, k0), (i1, j1, k1) = grid.evalActiveVoxelBoundingBox()
    shape = (i1 - i0 + 1, j1 - j0 + 1, k1 - k0 + 1)
    if np.prod(shape, dtype=float) > 2 ** 31:
        raise FileFormatError(f"{path}: grid {name!r}: its active region of {list(shape)} voxels is too large to read")
    arr = np.zeros(shape, dtype=dtype)
    grid.copyToArray(arr, ijk=(i0, j0, k0))
    first = origin + np.array([i0, j0, k0], float) @ axes
    return arr, first, voxel


def read_vdb(path, grid_name: str | None = None):
    """(array, voxel_size, center) of the active bounding box of a float grid (the named
    one, else the first): the grid as stored, not placed on a scene grid
    (``model.volume.read_volume_on_grid`` places it)."""
    arr, first, voxel = read_vdb_block(path, grid_name)
    center = first + (np.asarray(arr.shape) - 1) / 2.0 * voxel
    return arr, tuple(voxel), tuple(center)


def read_volume(path) -> np.ndarray:
    """A volume file (.npy or .vdb) as float64, checked: real finite numbers, 3-D, non-empty;
    a .vdb gives its active block (``model.volume.read_volume_on_grid`` places a file on a
    scene's grid)."""
    path = _regular_file(Path(path), "volume file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        arr = _read_npy(path)
    elif suffix == ".vdb":
        arr = read_vdb(path)[0]
    else:
        raise FileFormatError(f"{path}: unsupported volume extension; use .npy or .vdb")
    return checked_volume(path, arr)


def checked_volume(path, arr: np.ndarray) -> np.ndarray:
    """``arr``, the volume read from ``path``, as float64 if it is a non-empty 3-D array of real
    finite numbers, else a ``FileFormatError`` naming ``path`` and what is wrong."""
    if arr.ndim != 3 or arr.size == 0:
        raise FileFormatError(f"{path}: expected a non-empty 3-D array, got shape {arr.shape}")
    if np.iscomplexobj(arr):
        raise FileFormatError(f"{path}: complex values (dtype {arr.dtype}); give the real emission")
    if arr.dtype.names is not None:
        raise FileFormatError(f"{path}: a structured array (fields {list(arr.dtype.names)}); "
                              f"expected a plain 3-D array of numbers")
    if not np.issubdtype(arr.dtype, np.number):
        raise FileFormatError(f"{path}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise FileFormatError(f"{path}: {int(bad.sum())} NaN/inf voxel(s), first at index {idx}")
    return arr


def _read_npy(path: Path) -> np.ndarray:
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic[:4] == b"PK\x03\x04":                  # np.load would open it as a mapping
        raise FileFormatError(f"{path}: a .npz archive, not a .npy array; save the volume with numpy.save")
    if magic != b"\x93NUMPY":
        raise FileFormatError(f"{path}: not a .npy file (" + ("empty" if not magic else "no numpy header")
                              + "); save the volume with numpy.save")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise FileFormatError(f"{path}: holds Python objects (dtype object); expected a 3-D array of "
                                  f"numbers") from None
        raise FileFormatError(f"{path}: not a readable .npy file ({e})") from None
    except Exception as e:
        raise FileFormatError(f"{path}: not a readable .npy file ({e})") from None


def check_volume_shape(path, shape, grid_shape, refine: bool = False):
    """A ``FileFormatError`` unless a volume of ``shape`` read from ``path`` is one of a grid
    of ``grid_shape`` voxels, or with ``refine`` of an integer refinement of that grid."""
    base = np.asarray(grid_shape)
    ratio = np.asarray(shape) / base
    factor = int(round(float(ratio[0])))
    if factor == 1 and np.allclose(ratio, 1):
        return
    if refine and factor >= 1 and np.allclose(ratio, factor):
        return
    if refine:
        raise FileFormatError(f"{path}: shape {tuple(shape)} is neither [volume].shape {tuple(base)} "
                              f"nor an integer multiple of it")
    raise FileFormatError(f"{path}: shape {tuple(shape)} is not [volume].shape {tuple(base)}")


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
