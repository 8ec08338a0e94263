"""Output folders written as whole sets: the one output layer of every verb that writes
under ``--out`` (simulate, reconstruct, reconstruct-sequence, design, design optimize, the
calibrations, study, bench, the demo) and of the Blender add-on's jobs.  A verb opens its
set before the work with ``open_outputs`` (or ``outputs_of`` around a block of work).

Design (crash-consistent set replacement):

1. ``open()``: the target must be a folder (created if missing); a lock file
   ``.flametomo.lock`` (owner pid, host, start time; created with ``O_EXCL``) refuses a
   second run into the same folder, naming the owner; a lock whose pid is not alive on
   this host is stale and taken over with a warning.  Under the lock a leftover commit
   (below) is rolled forward, and a probe file checks that the folder is writable,
   all before any computing.
2. Every file of the run is written into the staging folder ``.flametomo-staging``
   inside the target (same file system, so the renames below are atomic).  A failed
   write (ENOSPC, EACCES, ...) is an ``OutputError`` naming the target path and the
   reason; the target is untouched.  While a reconstruction runs, its checkpoints live
   in the staging folder too, so ``--resume`` after a kill finds the latest one and a
   finished result in the target keeps its own checkpoint.
3. ``commit()``: each staged file is checked (size > 0 and its header re-read: .npy/.npz
   by numpy, images by OpenImageIO, JSON parsed, VDB opened when openvdb exists); then a
   small journal ``.flametomo-commit.json`` (files to move in, files of the old set to
   remove) is written atomically and the set is replaced in three phases: (1) every old
   member that is replaced or removed is moved aside into ``.flametomo-backup`` (same file
   system), (2) the new files are moved in, (3) the backup and the journal are deleted.
   A rename that fails in (1) or (2) (EPERM on an immutable file, EBUSY, EROFS, ...) rolls
   back: the new files go back to staging, the old ones back in place, and the
   ``OutputError`` names the user's file (its final path), the reason, and that the output
   folder is unchanged.  SIGINT is deferred while this runs.  A run killed during the
   commit leaves the journal: the next ``open()`` (or ``recover()``) rolls it forward from
   whatever state the files are in (each step is decided by which of staging, target and
   backup still hold a name), or back when a rename fails again, so the folder is always
   either the old complete set or the new complete set once recovered.  A staging folder
   without a journal is an unfinished run: discarded, except its checkpoint when the next
   run resumes.
4. Files in the target that are no member of the set family (a user's notes.txt, a
   sub-folder) are never touched.

Test hooks (environment variables):

* ``FLAME_TOMO_COMMIT_DELAY_S`` (seconds) sleeps after each rename of phase (2) so that
  kill tests can hit the commit.
* ``FLAME_TOMO_FAIL_RENAME`` makes renames of phases (1) and (2) fail with EPERM, as on an
  immutable file: a member's name (e.g. ``mip.png``) fails every rename of that member;
  ``random:<probability>:<seed>`` fails each rename with that probability (seeded, the
  same sequence in every commit).  The renames of a roll-back never fail by this hook.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import random
import shutil
import signal
import socket
import threading
import time
import warnings
from pathlib import Path

from . import io as _io
from .io import OutputError

LOCK = ".flametomo.lock"
STAGING = ".flametomo-staging"
JOURNAL = ".flametomo-commit.json"
BACKUP = ".flametomo-backup"
PROBE = ".flametomo-probe"
CHECKPOINT = "checkpoint.npz"


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or errno.errorcode.get(e.errno or 0, "write failed")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:           # alive, owned by another user
        return True
    except OSError:
        return False
    return True


@contextlib.contextmanager
def sigint_deferred():
    """Hold a Ctrl-C that arrives inside the block until its end (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


# -- checks of written files ---------------------------------------------------------------------

def check_written(path: Path) -> None:
    """Raise ``OutputError`` unless ``path`` is a non-empty file whose header reads back."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise OutputError(f"{path}: not written ({_reason(e)})", path, f"not written ({_reason(e)})") from None
    if size == 0:
        raise OutputError(f"{path}: written as an empty file (disk full?)", path,
                          "written as an empty file (disk full?)")
    ext = path.suffix.lower()
    try:
        if ext == ".npy":
            import numpy as np
            with open(path, "rb") as fh:
                version = np.lib.format.read_magic(fh)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(fh)
                need = fh.tell() + int(np.prod(shape)) * np.dtype(dtype).itemsize
            if size < need:
                raise ValueError(f"{size} bytes, the header needs {need}")
        elif ext == ".npz":
            import zipfile
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
                if bad is not None:
                    raise ValueError(f"member {bad} is corrupt")
        elif ext == ".json":
            json.loads(path.read_text())
        elif ext in (".exr", ".tif", ".tiff", ".png"):
            oiio = _io._oiio()
            inp = oiio.ImageInput.open(str(path))
            if inp is None:
                raise ValueError(oiio.geterror())
            ok = inp.read_image(inp.spec().format) is not None
            inp.close()
            if not ok:
                raise ValueError("pixels do not read back")
        elif ext == ".vdb":
            vdb = _io.openvdb_module()
            if vdb is not None:
                vdb.readAllGridMetadata(str(path))
    except OutputError:
        raise
    except Exception as e:
        raise OutputError(f"{path}: written file does not read back ({e})", path,
                          f"written file does not read back ({e})") from None


# -- the lock ------------------------------------------------------------------------------------

def _acquire_lock(target: Path) -> Path:
    lock = target / LOCK
    owner = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                held = json.loads(lock.read_text())
                pid, host = int(held["pid"]), str(held["host"])
            except FileNotFoundError:
                continue                          # released meanwhile: try again
            except (OSError, ValueError, KeyError, TypeError):
                held, pid, host = {}, None, socket.gethostname()   # a lock file cut short by a kill
            if host != socket.gethostname():
                raise OutputError(f"{target}: another run (pid {pid} on host {host}, since "
                                  f"{held.get('started')}) is writing into this folder; wait for it or "
                                  f"choose another output folder (delete {lock} if that run is gone)",
                                  lock, "locked") from None
            if pid is not None and _pid_alive(pid):
                raise OutputError(f"{target}: another run (pid {pid} on this host, since {held.get('started')}) "
                                  f"is writing into this folder; wait for it or choose another output folder",
                                  lock, "locked") from None
            warnings.warn(f"{target}: taking over the lock of a run that is gone "
                          f"(pid {pid} on {host}, since {held.get('started')})", stacklevel=3)
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
            continue
        except OSError as e:
            raise OutputError(f"{target}: cannot write into the output folder ({_reason(e)})",
                              target, _reason(e)) from None
        try:
            os.write(fd, json.dumps(owner).encode())
        except OSError as e:
            os.close(fd)
            lock.unlink(missing_ok=True)
            raise OutputError(f"{target}: cannot write into the output folder ({_reason(e)})",
                              target, _reason(e)) from None
        os.close(fd)
        return lock
    raise OutputError(f"{target}: could not take the lock {lock}", lock, "locked")


# -- recovery ------------------------------------------------------------------------------------

class _Renames:
    """The forward renames of one commit or recovery, with the ``FLAME_TOMO_FAIL_RENAME`` hook."""

    def __init__(self):
        spec = os.environ.get("FLAME_TOMO_FAIL_RENAME", "").strip()
        self.name, self.rng, self.p = None, None, 0.0
        if spec.startswith("random:"):
            try:
                _, p, seed = spec.split(":")
                self.p, self.rng = float(p), random.Random(int(seed))
            except ValueError:
                raise OutputError(f"FLAME_TOMO_FAIL_RENAME={spec!r}: expected a file name or "
                                  f"random:<probability>:<seed>", None, "bad test hook") from None
        elif spec:
            self.name = spec
        self.delay = float(os.environ.get("FLAME_TOMO_COMMIT_DELAY_S", "0") or 0)

    def __call__(self, src: Path, dst: Path, name: str) -> None:
        try:
            if (self.name is not None and name == self.name) or (self.rng is not None
                                                                  and self.rng.random() < self.p):
                raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), str(src))
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        except OSError as e:
            e.member = name                    # type: ignore[attr-defined]  # the user's file, for the message
            raise


def _roll_forward(target: Path, journal: dict, rename: _Renames) -> None:
    """Phases (1) and (2) from whatever state the files are in: a name still in staging
    has not been moved in yet (its old file, if any, goes aside first)."""
    staging, backup = target / STAGING, target / BACKUP
    for name in journal["move"]:                                    # (1) the old files aside
        if (staging / name).exists() and (target / name).exists():
            rename(target / name, backup / name, name)
    for name in journal["remove"]:
        if (target / name).exists():
            rename(target / name, backup / name, name)
    for name in journal["move"]:                                    # (2) the new ones in
        if (staging / name).exists():
            rename(staging / name, target / name, name)
            if rename.delay > 0:
                time.sleep(rename.delay)
    _fsync_dir(target)


def _roll_back(target: Path, journal: dict) -> None:
    """Undo phases (1) and (2): a name no longer in staging was moved in (the new file),
    a name in the backup is an old file moved aside."""
    staging, backup = target / STAGING, target / BACKUP
    for name in journal["move"]:
        if not (staging / name).exists() and (target / name).exists():
            (staging / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(target / name, staging / name)
    for name in [*journal["move"], *journal["remove"]]:
        if (backup / name).exists():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(backup / name, target / name)
    _fsync_dir(target)


def _finish(target: Path) -> None:
    """Phase (3): the backup goes, then the journal (a backup without a journal is stale)."""
    shutil.rmtree(target / BACKUP, ignore_errors=True)
    (target / JOURNAL).unlink(missing_ok=True)
    _fsync_dir(target)


def _apply_journal(target: Path, journal: dict) -> None:
    """Replace the old set by the staged one (the phases of the module docstring); on a
    failed rename roll back and raise an ``OutputError`` naming the member's final path
    (``restored`` tells whether the old set is back in place)."""
    journal = {"move": list(journal.get("move", [])), "remove": list(journal.get("remove", []))}
    try:
        _roll_forward(target, journal, _Renames())
    except OSError as e:
        member = target / getattr(e, "member", Path(e.filename or "?").name)
        try:
            _roll_back(target, journal)
        except OSError as e2:                 # the journal stays: the next open() tries again
            err = OutputError(f"{member}: cannot replace ({_reason(e)}), and restoring the old set failed too "
                              f"({_reason(e2)}); the next run into {target} completes or undoes the "
                              f"replacement", member, _reason(e))
            err.restored = False              # type: ignore[attr-defined]
            raise err from None
        (target / JOURNAL).unlink(missing_ok=True)
        shutil.rmtree(target / BACKUP, ignore_errors=True)
        _fsync_dir(target)
        err = OutputError(f"{member}: cannot replace ({_reason(e)}); the output folder is unchanged",
                          member, _reason(e))
        err.restored = True                   # type: ignore[attr-defined]
        raise err from None
    _finish(target)


def recover(target, keep_checkpoint: bool = False) -> str | None:
    """Finish or discard what a killed run left in ``target``: a commit journal is rolled
    forward (back when a rename fails: ``OutputError``); a staging folder without a journal
    is removed (all but its checkpoint when ``keep_checkpoint``), as is a stale backup
    folder.  Call it under the lock (``OutputSet.open`` does).  Returns a note of what was
    done, or None."""
    target = Path(target)
    journal_path, staging = target / JOURNAL, target / STAGING
    note = None
    if journal_path.exists():
        try:
            journal = json.loads(journal_path.read_text())
            n = len(journal["move"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            note = f"{target}: discarded an unreadable commit journal ({e})"
            journal_path.unlink(missing_ok=True)
        else:
            try:
                _apply_journal(target, journal)
                note = f"{target}: completed the interrupted replacement of {n} file(s)"
            except OutputError as e:
                if not getattr(e, "restored", False):
                    raise
                note = f"{target}: undid an interrupted replacement, the old set is kept ({e.reason})"
    shutil.rmtree(target / BACKUP, ignore_errors=True)        # stale: its journal is gone
    for tmp in target.glob(JOURNAL + ".*"):
        tmp.unlink(missing_ok=True)
    if staging.is_dir():
        for p in sorted(staging.rglob("*"), reverse=True):
            if keep_checkpoint and p == staging / CHECKPOINT:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        if not any(staging.iterdir()):
            staging.rmdir()
    return note


class OutputSet:
    """The files of one run, written into ``target`` as one set (module docstring).

    ``family``: every name a set of this kind may hold (relative paths); a member of the
    family that the new set lacks is removed at the commit (an old recon.vdb must not stay
    beside a new recon.npy).  A name with a wildcard (``design_*.npz``) stands for every
    file of the folder it matches when the set is opened (an older run's per-scene files
    belong to the old set).  Use as a context manager, or call ``open`` and ``close``::

        with OutputSet(out, family) as outset:       # checks, lock, recovery: before work
            outset.write("recon.npy", lambda path: write_npy(path, x))
            outset.commit()
    """

    def __init__(self, target, family=(), resume: bool = False):
        self.target = Path(target)
        self.patterns = {f for f in family if any(c in f for c in "*?[")}
        self.family = set(family) - self.patterns
        self.resume = resume
        self.staged: dict[str, Path] = {}
        self.pending: set[str] = set()          # staged since the last commit
        self.lock: Path | None = None
        self.committed = False
        self.notes: list[str] = []

    @property
    def staging(self) -> Path:
        return self.target / STAGING

    def final_path(self, name: str) -> Path:
        return self.target / name

    # -- open / close ------------------------------------------------------------------------
    def open(self) -> OutputSet:
        t = self.target
        if t.exists() and not t.is_dir():
            raise OutputError(f"--out {str(t)!r} exists and is not a folder", t, "not a folder")
        try:
            t.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"--out {str(t)!r}: cannot create the output folder ({_reason(e)})",
                              t, _reason(e)) from None
        self.lock = _acquire_lock(t)
        try:
            note = recover(t, keep_checkpoint=self.resume)
            if note:
                self.notes.append(note)
                warnings.warn(note, stacklevel=2)
            for pattern in sorted(self.patterns):
                self.family |= {p.relative_to(t).as_posix() for p in t.glob(pattern) if p.is_file()}
            probe = t / f"{PROBE}-{os.getpid()}"
            try:
                with open(probe, "wb") as fh:
                    fh.write(b"\0" * 4096)
                    fh.flush()
                    os.fsync(fh.fileno())
            finally:
                probe.unlink(missing_ok=True)
            self.staging.mkdir(exist_ok=True)
        except OSError as e:
            self.close()
            raise OutputError(f"--out {str(t)!r}: cannot write into the output folder ({_reason(e)})",
                              t, _reason(e)) from None
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Release the lock; an uncommitted staging folder is removed, except a checkpoint
        in it (so that ``--resume`` can continue an interrupted or failed run)."""
        if self.lock is None:
            return
        with contextlib.suppress(OSError, OutputError):
            recover(self.target, keep_checkpoint=True)
        self.lock.unlink(missing_ok=True)
        self.lock = None

    def __enter__(self) -> OutputSet:
        return self.open() if self.lock is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writing -----------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        """Where ``name`` is staged (its parent folder exists)."""
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write(self, name: str, writer) -> Path:
        """``writer(staged_path)`` writes the file; a failure is an ``OutputError`` naming the
        file's final path and the reason.  Returns the final path."""
        final = self.final_path(name)
        try:
            writer(self.path(name))
        except OutputError as e:
            raise OutputError(f"{final}: cannot write ({e.reason})", final, e.reason) from None
        except OSError as e:
            raise OutputError(f"{final}: cannot write ({_reason(e)})", final, _reason(e)) from None
        self.staged[name] = self.staging / name
        self.pending.add(name)
        return final

    def add(self, name: str) -> Path:
        """Count a file already written at ``path(name)`` (a checkpoint) in the set."""
        self.staged[name] = self.staging / name
        self.pending.add(name)
        return self.final_path(name)

    def commit(self) -> dict:
        """Check every staged file and replace the target's set by them (module docstring).
        Returns {name: final path}.  A set may be committed again after more writes (a
        study that keeps what it measured so far): only the files written since are moved,
        and the earlier ones stay members of the set."""
        for name in sorted(self.pending):
            try:
                check_written(self.staged[name])
            except OutputError as e:
                raise OutputError(f"{self.final_path(name)}: {e.reason}; the output folder is unchanged",
                                  self.final_path(name), e.reason) from None
        journal = {"move": sorted(self.pending), "remove": sorted(self.family - set(self.staged))}
        jpath = self.target / JOURNAL
        tmp = self.target / (JOURNAL + f".{os.getpid()}")
        with sigint_deferred():
            try:
                for p in (self.staged[n] for n in self.pending):   # the data on disk before the journal names it
                    with open(p, "rb") as fh:
                        os.fsync(fh.fileno())
                with open(tmp, "w") as fh:
                    fh.write(json.dumps(journal))
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, jpath)
                _fsync_dir(self.target)
            except OSError as e:
                tmp.unlink(missing_ok=True)
                raise OutputError(f"{jpath}: cannot write ({_reason(e)}); the output folder is unchanged",
                                  jpath, _reason(e)) from None
            _apply_journal(self.target, journal)          # rolls back and raises on a failed rename
            shutil.rmtree(self.staging, ignore_errors=True)
        self.committed = True
        self.pending.clear()
        return {name: str(self.final_path(name)) for name in self.staged}


def open_outputs(target, family=(), resume: bool = False) -> OutputSet:
    """The output folder of a verb, opened (a folder, writable, locked, leftovers recovered)
    before any work: every verb that writes files under ``--out`` starts with this."""
    return OutputSet(target, family, resume=resume).open()


@contextlib.contextmanager
def outputs_of(out, family=()):
    """The output set of a block of work: ``out`` a folder (opened here, before the block;
    committed when the block ends without an error; closed always) or an ``OutputSet`` a
    caller opened earlier (used as it is: that caller commits).  Studies and benches write
    their files with ``outset.write(name, writer)`` inside the block."""
    if isinstance(out, OutputSet):
        yield out
        return
    outset = open_outputs(out, family)
    try:
        yield outset
        if outset.pending or not outset.committed:
            outset.commit()
    finally:
        outset.close()


def check_output_file(path) -> Path:
    """Before the work of a verb that writes one file (``bench --json FILE``): ``path`` is
    no folder and its folder exists (or can be made) and takes a file.  ``OutputError``
    otherwise; the file itself is written later with ``io.atomic_write``."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give a file name", path, "is a folder")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{path}: {parent} is not a folder", path, "not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f"{PROBE}-{os.getpid()}"
        try:
            with open(probe, "wb") as fh:
                fh.write(b"\0")
        finally:
            probe.unlink(missing_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot write into {parent} ({_reason(e)})", path, _reason(e)) from None
    return path


def current_set(target, family) -> dict:
    """{name: bytes} of the family's files present in ``target`` (tests compare sets)."""
    target = Path(target)
    return {n: (target / n).read_bytes() for n in sorted(family) if (target / n).is_file()}
