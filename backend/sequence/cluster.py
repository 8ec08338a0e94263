"""The Dask cluster of a sequence and its signals: a scheduler's address checked and
connected to, the local workers planned (cores, memory) and started, Dask's log records kept
off stderr, and the run's Ctrl-C (``CtrlC``), which never leaves a half-closed cluster.
"""
from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading

import numpy as np

from ..scene.scene import ReconstructionSettings, Scene
from .frames import SequenceError


def local_worker_env(workers: int) -> dict:
    """Environment of a local cluster's workers: PoCL (the OpenCL CPU device) runs every kernel
    on all the machine's cores, so N workers on one CPU share them, ``cpus // N`` threads each
    (``POCL_MAX_PTHREAD_COUNT``), instead of N × cpus threads fighting; a GPU ignores it.  A
    value the user set is kept."""
    if "POCL_MAX_PTHREAD_COUNT" in os.environ:
        return {}
    return {"POCL_MAX_PTHREAD_COUNT": str(max(1, (os.cpu_count() or 1) // max(workers, 1)))}


#: the form ``--scheduler`` expects
SCHEDULER_FORM = "tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)"
#: seconds a scheduler has to answer: an address that does not answer is said at once, not after Dask's 30 s
CONNECT_TIMEOUT_S = 5
#: a local worker process's memory besides its models and volumes (Python, NumPy, Dask, the
#: OpenCL runtime: about 225 MB measured on PoCL)
WORKER_BASE_BYTES = 300e6
#: set to 1 to keep Dask's own log records (the CLI's FLAME_TOMO_DEBUG)
DEBUG_ENV = "FLAME_TOMO_DEBUG"


def _distributed():
    try:
        import distributed
    except ImportError:
        raise SequenceError("reconstruct-sequence needs Dask: pip install \"dask[distributed]\"") from None
    return distributed


def check_scheduler_address(address: str) -> str:
    """``address`` as Dask spells it (``tcp://`` added where left out), or ``SequenceError``
    naming it and the expected form: said before any work."""
    _distributed()
    from distributed.comm import parse_address, parse_host_port, registry
    try:
        scheme, location = parse_address(address)
        registry.get_backend(scheme)                # an unknown scheme: ValueError naming the known ones
        if scheme in ("tcp", "tls", "ws", "wss"):
            _, port = parse_host_port(location)
            if not 0 < int(port) < 65536:
                raise ValueError(f"port {port} is not in 1..65535")
    except (ValueError, TypeError) as e:
        why = " ".join(str(e).split())
        raise SequenceError(f"--scheduler {address!r}: not a scheduler address ({why}); expected "
                            f"{SCHEDULER_FORM}") from None
    return f"{scheme}://{location}"


def connect_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``address`` (``check_scheduler_address``);
    one that does not answer within ``timeout`` s is a ``SequenceError`` with the reason."""
    address = check_scheduler_address(address)
    try:
        _handshake(address, timeout)
        return _distributed().Client(address, timeout=f"{timeout}s")
    except (OSError, ValueError) as e:          # TimeoutError, a refused connection, an unknown host
        cause = e.__cause__ if e.__cause__ is not None else e
        why = " ".join(str(cause).split()) or "it accepts the connection but sends no Dask handshake"
        if "] " in why:                        # Dask wraps the socket's error in its connector's repr
            why = why.rsplit("] ", 1)[1]
        raise SequenceError(f"--scheduler {address}: no scheduler answers within {timeout:g} s ({why}); "
                            f"check HOST:PORT, start one there with `dask scheduler`, or leave --scheduler "
                            f"out for a local cluster") from None
    except Exception as e:                     # another server's bytes read as Dask's handshake
        why = " ".join(f"{type(e).__name__}: {e}".split())
        raise SequenceError(f"--scheduler {address}: what answers there is no Dask scheduler "
                            f"({why[:120]}); check HOST:PORT (a scheduler listens on 8786 unless told "
                            f"otherwise)") from None


def _handshake(address: str, timeout: float) -> None:
    """Dask's handshake with ``address`` (``distributed.comm.connect``) within ``timeout`` s all
    told: ``Client``'s timeout covers the connection, not a server that accepts it and then says
    nothing.  In a thread of its own: the caller may be inside an event loop (a notebook)."""
    import asyncio

    from distributed.comm import connect
    _reachable(address, timeout)
    failed: list[BaseException] = []

    async def talk():
        comm = await asyncio.wait_for(connect(address, timeout=timeout), timeout + 1)
        await comm.close()

    def run():
        try:
            asyncio.run(talk())
        except BaseException as e:            # handed to the caller
            failed.append(e)

    thread = threading.Thread(target=run, daemon=True, name="flametomo-scheduler-handshake")
    thread.start()
    thread.join(timeout + 3)
    if thread.is_alive():
        raise TimeoutError()
    if failed:
        raise failed[0]


def _reachable(address: str, timeout: float) -> None:
    """One plain TCP connection first: a refused port is said at once.  Dask's ``connect``
    retries until its timeout, and a retry to a free local port can meet itself (a TCP
    self-connection), which would read as a server that accepts and says nothing."""
    import socket
    from urllib.parse import urlsplit
    parts = urlsplit(address)
    if parts.scheme not in ("tcp", "tls") or parts.port is None:
        return
    with socket.create_connection((parts.hostname or "", parts.port), timeout=timeout) as s:
        if s.getsockname() == s.getpeername():
            raise ConnectionRefusedError("Connection refused")


def worker_bytes(scene: Scene, backend: str = "opencl", settings: ReconstructionSettings | None = None) -> float:
    """Host memory one local worker process holds: its own (``WORKER_BASE_BYTES``), the
    cameras' models (``resources.estimate_model``, kept for every later frame) and the solver's
    volumes."""
    from ..model.resources import SOLVER_VOLUMES, estimate_model
    settings = settings or scene.reconstruction
    models = sum(estimate_model(c, scene.volume, backend).host_bytes for c in scene.cameras)
    voxels = float(np.prod([float(n) for n in scene.volume.shape]))
    return WORKER_BASE_BYTES + models + 4.0 * voxels * (SOLVER_VOLUMES + 2 * settings.subsets)


def plan_workers(scene: Scene, requested: int | None, frames: int, backend: str = "opencl",
                 settings: ReconstructionSettings | None = None, cpus: int | None = None,
                 available: float | None = None) -> tuple[int, list[str]]:
    """(local worker processes to start, one note per cap): ``requested`` (default 1) capped at
    the frames to do, the machine's cores (``cpus``) and the workers whose memory
    (``worker_bytes``) fits the memory available now (``available``); ``SequenceError`` when not
    even one does."""
    from ..model.resources import gib, host_available
    n = requested or 1
    notes = []
    cpus = cpus or os.cpu_count() or 1
    if n > max(frames, 1):
        n = max(frames, 1)
        notes.append(f"{n} (one per frame to do)")
    if n > cpus:
        n = cpus
        notes.append(f"{cpus} (the machine's cores)")
    need = worker_bytes(scene, "numpy" if backend == "csr" else backend, settings)
    available = host_available() if available is None else available
    if available is not None and n * need > available:
        fit = int(available // need)
        if fit < 1:
            raise SequenceError(f"one worker process needs about {gib(need)} of memory (its models and volumes) "
                                f"but {gib(available)} are available; use fewer voxels or cameras, or another "
                                f"machine (--scheduler)")
        notes.append(f"{fit} (each needs about {gib(need)} of memory, {gib(available)} available)")
        n = fit
    if requested is not None and notes:
        return n, [f"note: --workers {requested}: starting {n} worker(s): capped at " + "; then at ".join(notes)]
    return n, []


def _worker_plugin():
    """The local cluster's worker processes (a ``distributed.WorkerPlugin``): they ignore
    Ctrl-C, which a terminal sends to them too (the client cancels and shuts them down; a
    worker stopped by it would print its traceback and be restarted), and end with
    ``os._exit`` when closed: they hold nothing to save, and a cancelled frame's OpenCL threads
    would otherwise keep the interpreter's exit waiting and abort it ("terminate called ...")."""
    from distributed import WorkerPlugin

    class QuietExit(WorkerPlugin):
        name = "flametomo-quiet-exit"

        def setup(self, worker):
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

        def teardown(self, worker):
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(0)

    return QuietExit()


@contextlib.contextmanager
def _sigint_blocked():
    """SIGINT blocked in this thread while the local cluster starts: the threads it starts
    (Dask's event loop and the ones that spawn the worker processes, now and when a worker is
    restarted) inherit the mask, and so do the worker processes, so a terminal's Ctrl-C never
    reaches a worker, not even while it imports.  multiprocessing's resource tracker unblocks
    SIGINT in the thread that first starts it: started here, beforehand.  A Ctrl-C meanwhile
    stays pending and arrives when the block ends."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker
        resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def start_cluster(workers: int | None = None, scheduler: str | None = None, threads_per_worker: int = 1,
                  ctrl_c: CtrlC | None = None):
    """(a ``distributed.Client``, the cluster it owns or None): a ``LocalCluster`` of
    ``workers`` processes (default: one; see ``local_worker_env`` for why more on one CPU
    rarely pays) with one thread each, or the running scheduler at ``scheduler``.  A Ctrl-C
    while the cluster starts (``_sigint_blocked``; ``ctrl_c``'s ``deferred``) is raised once it
    has started, and the cluster closed: one cut into Dask's start would leave the half-started
    cluster to Dask's exit handler and its tracebacks."""
    distributed = _distributed()
    if scheduler:
        return connect_scheduler(scheduler), None
    n = workers or 1
    quiet = os.environ.get(DEBUG_ENV) != "1"
    cluster = client = None
    try:
        with (ctrl_c.deferred() if ctrl_c is not None else contextlib.nullcontext()), _sigint_blocked():
            # silence_logs: the workers' log records stay in them (a failed task is reported by
            # the client, one line per frame, not as Dask's "Compute Failed" block with its traceback)
            # the scheduler's HTTP server on a free port: without one Dask takes 8787 and warns
            # when another cluster holds it
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                                               dashboard_address=":0" if _has_dashboard() else "127.0.0.1:0",
                                               env=local_worker_env(n),
                                               silence_logs=logging.CRITICAL if quiet else logging.WARN)
            client = distributed.Client(cluster)
            client.register_plugin(_worker_plugin())
    except BaseException:
        if ctrl_c is not None:
            ctrl_c.cleaning_up()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        raise
    return client, cluster


def _has_dashboard() -> bool:
    """Dask's dashboard needs bokeh."""
    import importlib.util
    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def dask_logs_quiet():
    """Dask's log records in this process (the scheduler of a local cluster, the client: a
    failed or cancelled task, a worker shutting down) kept off stderr for the run: every
    failure reaches the user as one line naming the frame.  ``FLAME_TOMO_DEBUG=1`` keeps them."""
    if os.environ.get(DEBUG_ENV) == "1":
        yield
        return
    _distributed()                              # its logging is configured when imported
    # the handlers of "distributed" (its children propagate to them, with levels of their own);
    # asyncio and tornado log through the root logger's last resort
    handlers = list(logging.getLogger("distributed").handlers)
    loggers = [logging.getLogger(name) for name in ("asyncio", "tornado", "bokeh")]
    saved = [h.level for h in handlers], [lg.level for lg in loggers]
    for h in handlers:
        h.setLevel(logging.CRITICAL + 1)
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for h, level in zip(handlers, saved[0]):
            h.setLevel(level)
        for lg, level in zip(loggers, saved[1]):
            lg.setLevel(level)


class CtrlC:
    """The run's Ctrl-C (main thread only): the first raises ``KeyboardInterrupt`` (the run
    cancels); a later one, while the run writes ``sequence.json``, shuts the cluster down and
    releases the folder, only says it is on its way: interrupting that clean-up would leave the
    lock, the staging folder and worker processes behind."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.count = 0                      # Ctrl-Cs seen
        self.interrupted = False            # the run was cancelled by one (maybe through a deferring commit)
        self.waiting = False                # in the clean-up: a Ctrl-C waits for it
        self.said = False
        self.deferring = False              # in ``deferred``: a Ctrl-C is held until its end
        self.pending = False
        self.previous = None

    def _handler(self, signum, frame):
        self.count += 1
        if self.deferring and not self.waiting:
            self.pending = True
            return
        if not self.waiting:
            self.interrupted = self.waiting = True
            raise KeyboardInterrupt
        if not self.said:
            self.said = True
            with contextlib.suppress(Exception):     # a print cut into by this one: say nothing
                print("cancelling: shutting the workers down and releasing the output folder; a moment",
                      file=self.stream, flush=True)

    def cancelling(self):
        """The run is cancelled (the Ctrl-C may have come through a commit's deferral): from now
        on Ctrl-C waits."""
        self.interrupted = self.waiting = True

    def cleaning_up(self):
        """The clean-up has begun: a Ctrl-C waits for its end."""
        self.waiting = True

    @contextlib.contextmanager
    def deferred(self):
        """A Ctrl-C inside the block is raised at its end (not inside Dask's cluster start)."""
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
        if self.pending and not self.waiting:
            self.pending = False
            self.interrupted = self.waiting = True
            raise KeyboardInterrupt

    def __enter__(self) -> CtrlC:
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
            self.previous = None
