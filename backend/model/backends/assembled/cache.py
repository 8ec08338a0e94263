"""The assembled matrices kept: on disk under a fingerprint of everything a matrix depends
on, and in this process.

``fingerprint`` hashes the camera's scene entries (not its name), the grid, the cells and
the format version; ``AssemblyCache`` keeps each matrix as ``<key>.csr``, written atomically
on a background thread (``cache_writes_after`` holds the writes while a solver runs where
that thread cannot run at idle priority); ``assembled_matrix`` is the one call that loads or
builds and stores.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...occluders import read_transmission
from .matrices import FORMAT_VERSION, CameraCells, assemble

CACHE_ENV = "FLAME_TOMOGRAPHY_CACHE"


def default_cache_dir() -> Path:
    """``$FLAME_TOMOGRAPHY_CACHE``, else ``$XDG_CACHE_HOME/flame_tomography``, else
    ``~/.cache/flame_tomography``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "flame_tomography"


def _camera_entries(camera) -> dict:
    """Everything about a camera the matrix depends on (its name does not: cameras of
    other scenes, frames and workers with the same optics share one matrix)."""
    import dataclasses
    d = dataclasses.asdict(camera)
    d.pop("name", None)
    d["kind"] = camera.kind
    # an occluder's or mask's image by its content, not by where the project folder is
    for table in [*d.get("occluders", ()), *([d["coded_mask"]] if "coded_mask" in d else [])]:
        table.pop("folder", None)
        table.pop("image", None)
    occluders = camera.plane_occluders
    if occluders:
        d["transmissions"] = [hashlib.sha256(np.ascontiguousarray(o.image if o.image is not None else
                                                                  read_transmission(o.file, o.folder)).tobytes())
                              .hexdigest() for o in occluders if o.shape == "image"]
    return d


def fingerprint(camera, grid, cells=None, dtype=np.float32) -> str:
    """sha256 of the camera's entries, the grid, the cells and the format version."""
    cells = None if cells is None else np.asarray(cells, bool).astype(int).tolist()
    doc = {"format": FORMAT_VERSION, "camera": _camera_entries(camera),
           "grid": {"shape": [int(n) for n in grid.shape], "voxel_size": [float(v) for v in grid.voxel_size],
                    "center": [float(v) for v in grid.center]},
           "cells": cells, "dtype": np.dtype(dtype).name}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=_json_default).encode()).hexdigest()


def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"cannot fingerprint {type(v).__name__}")


class CacheError(ValueError):
    """A cached matrix that cannot be used (truncated, corrupt, another key); it is rebuilt."""


#: a cache file is a stream of .npy records: header (format, rows, columns, non-zeros), key
#: (ASCII bytes), data, indices, indptr; plain records, so writing and reading are a copy each
#: (no zip CRC over hundreds of megabytes)
CACHE_SUFFIX = ".csr"
#: temporary files of writes that a killed process left are removed after this many seconds
STALE_WRITE_S = 3600.0

_WRITES: dict[Path, Any] = {}        # path -> the Future of its background write (this process)
_WRITER: list = []                   # the one background writer thread (made on first use)
_HELD: list[list] = []               # writes held by ``cache_writes_after`` blocks, innermost last
_LOCK = threading.Lock()


def _read_header(fh, key: str, path: Path) -> np.ndarray:
    head = np.load(fh, allow_pickle=False)
    stored = np.load(fh, allow_pickle=False)
    if head.shape != (4,) or stored.dtype != np.uint8 or stored.tobytes() != key.encode() \
            or int(head[0]) != FORMAT_VERSION:
        raise CacheError(f"{path}: written for another camera or format")
    return head


@dataclass
class AssemblyCache:
    """Matrices on disk, one ``<key>.csr`` per camera and cell subset, under ``folder``
    (default ``default_cache_dir()/matrices``).  ``enabled=False``: build, never store."""
    folder: Path | None = None
    enabled: bool = True

    def __post_init__(self):
        self.folder = Path(self.folder) if self.folder is not None else default_cache_dir() / "matrices"

    @staticmethod
    def of(cache) -> AssemblyCache:
        """``cache``: an ``AssemblyCache``, a folder, None (the default folder) or False (off)."""
        if isinstance(cache, AssemblyCache):
            return cache
        if cache is False:
            return AssemblyCache(enabled=False)
        return AssemblyCache(None if cache in (None, True) else Path(cache) / "matrices")

    def path(self, key: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{key}{CACHE_SUFFIX}"

    def load(self, key: str):
        """The matrix stored under ``key``; None when there is none; ``CacheError`` when the
        file is unusable."""
        path = self.path(key)
        _wait_for_write(path)
        if not self.enabled or not path.is_file():
            return None
        import scipy.sparse as sp
        try:
            with open(path, "rb") as fh:
                head = _read_header(fh, key, path)
                data, indices, indptr = (np.load(fh, allow_pickle=False) for _ in range(3))
        except CacheError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise CacheError(f"{path}: unreadable ({e})") from None
        shape = (int(head[1]), int(head[2]))
        if (indptr.shape != (shape[0] + 1,) or indptr[0] != 0 or indptr[-1] != data.size or data.size != head[3]
                or indices.size != data.size or data.dtype != np.float32 or np.any(np.diff(indptr) < 0)
                or (indices.size and (indices.min() < 0 or indices.max() >= shape[1]))
                or not np.all(np.isfinite(data))):
            raise CacheError(f"{path}: inconsistent matrix")
        M = sp.csr_matrix((data, indices, indptr), shape=shape)
        M.has_sorted_indices = True
        return M

    def nnz(self, key: str) -> int | None:
        """The non-zeros of the matrix stored under ``key`` (its header only), or None."""
        path = self.path(key)
        _wait_for_write(path)
        if not self.enabled or not path.is_file():
            return None
        try:
            with open(path, "rb") as fh:
                return int(_read_header(fh, key, path)[3])
        except (OSError, ValueError, EOFError):
            return None

    def store(self, key: str, M, wait: bool = False) -> Path | None:
        """Write ``M`` under ``key`` atomically (a temporary file renamed into place once it is
        on disk, so a reader never sees half a file), on a background thread unless ``wait``:
        the solver starts while the file is written (``wait_for_cache_writes``; the process
        waits for it at exit).  A cache that cannot be written is skipped; matrices are never
        changed in place, so the thread reads what was built."""
        if not self.enabled:
            return None
        path = self.path(key)
        head = np.array([FORMAT_VERSION, M.shape[0], M.shape[1], M.nnz], np.int64)

        def write(tmp: Path):
            with open(tmp, "wb") as fh:
                for a in (head, np.frombuffer(key.encode(), np.uint8), M.data, M.indices, M.indptr):
                    np.save(fh, np.ascontiguousarray(a), allow_pickle=False)

        def job():
            from ....files import io
            if not path.parent.is_dir():     # a temporary cache folder already removed
                return None
            try:
                io.atomic_write(path, write)
            except io.OutputError:
                return None
            self._tidy()
            return path

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError:
            return None
        if wait or not BACKGROUND_WRITES:
            return job()
        with _LOCK:
            running = _WRITES.get(path)
            if (running is not None and not running.done()) or any(path == p for held in _HELD for p, _ in held):
                return path                  # already on its way
            if _HELD:
                _HELD[-1].append((path, job))
            else:
                _submit(path, job)
        return path

    def _tidy(self):
        """Remove what is never read again: temporary files a killed process left and the
        files of older cache formats (``.npz``)."""
        assert self.folder is not None
        now = time.time()
        for f in list(self.folder.glob(".*")) + list(self.folder.glob("*.npz")):
            try:
                if f.suffix == ".npz" or now - f.stat().st_mtime > STALE_WRITE_S:
                    f.unlink()
            except OSError:
                pass


def _submit(path: Path, job):
    """Queue ``job`` on the background writer (caller holds ``_LOCK``)."""
    if not _WRITER:
        from concurrent.futures import ThreadPoolExecutor
        _WRITER.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="ft-cache",
                                          initializer=_lower_priority))
    _WRITES[path] = _WRITER[0].submit(job)


#: cache files written on a background thread (False: by the thread that built the matrix; a
#: host application whose main thread must not run beside another Python thread sets it)
BACKGROUND_WRITES = True
#: Linux runs the writer thread at idle priority: it then takes only what the solver leaves
IDLE_WRITER = sys.platform.startswith("linux") and hasattr(os, "SCHED_IDLE")


@contextmanager
def cache_writes_after():
    """Where the writer cannot run at idle priority, hold the cache writes of matrices built
    inside the block until it ends, so the solver's iterations run without a file being
    copied beside them (the copy of a 433 MB matrix into the page cache slowed the first
    iterations by half on this CPU at normal priority); the process waits for them at exit.
    At idle priority (``IDLE_WRITER``) the write goes on at once, in the solver's gaps."""
    if IDLE_WRITER:
        yield
        return
    with _LOCK:
        _HELD.append([])
    try:
        yield
    finally:
        with _LOCK:
            for path, job in _HELD.pop():
                _submit(path, job)


def _lower_priority():
    """The writer thread at idle priority (Linux: pid 0 is the calling thread, not the process)."""
    if IDLE_WRITER:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass


def _wait_for_write(path: Path):
    with _LOCK:
        pending = _WRITES.pop(path, None)
    if pending is not None:
        pending.result()


def wait_for_cache_writes():
    """Wait until every matrix this process stored is on disk (or was skipped)."""
    with _LOCK:
        pending = list(_WRITES.values())
        _WRITES.clear()
    for f in pending:
        f.result()


_MEMORY: dict[str, Any] = {}     # key -> matrix, this process (cleared by ``clear_memory``)
_MEMORY_LIMIT_BYTES = 2e9            # the oldest matrices are forgotten beyond this (the disk keeps them)


def _nbytes(M) -> int:
    return int(M.data.nbytes + M.indices.nbytes + M.indptr.nbytes)


def clear_memory():
    """Forget the matrices held in this process (the disk cache stays)."""
    with _LOCK:
        _MEMORY.clear()


def assembled_matrix(camera, grid, cells=None, cache=None, cameras: CameraCells | None = None,
                     info: dict | None = None):
    """The float32 CSR matrix of ``camera`` on ``grid`` over ``cells``: from this process,
    else from the disk cache (``cache``: see ``AssemblyCache.of``), else assembled (and
    stored).  ``info`` (a dict) receives ``source`` ("memory", "disk" or "built"), the
    seconds it took and, where a cache file was unusable, why."""
    store = AssemblyCache.of(cache)
    key = fingerprint(camera, grid, cells)
    t0 = time.perf_counter()
    info = {} if info is None else info
    info["key"] = key
    M = _MEMORY.get(key)
    if M is not None:
        if store.enabled and not store.path(key).is_file():  # another folder (a write on its way is not redone)
            store.store(key, M)
        info.update(source="memory", seconds=time.perf_counter() - t0, nnz=int(M.nnz))
        return M
    M = None
    try:
        M = store.load(key)
        source = "disk"
    except CacheError as e:
        info["cache_problem"] = str(e)
    if M is None:
        cells_of = cameras or CameraCells(camera, grid)
        M = assemble(cells_of.model(), cells)
        source = "built"
        store.store(key, M)
    with _LOCK:                      # cameras may be assembled on several threads at once
        _MEMORY[key] = M
        while len(_MEMORY) > 1 and sum(_nbytes(m) for m in _MEMORY.values()) > _MEMORY_LIMIT_BYTES:
            _MEMORY.pop(next(iter(_MEMORY)))
    info.update(source=source, seconds=time.perf_counter() - t0, nnz=int(M.nnz))
    return M


def cached_nnz(store: AssemblyCache, key: str) -> int | None:
    """The non-zeros of a matrix in this process or in the cache (its header only), or None."""
    M = _MEMORY.get(key)
    return int(M.nnz) if M is not None else store.nnz(key)
