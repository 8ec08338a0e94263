"""Long jobs off Blender's main thread: ``Job``, the base of every one (simulate and
reconstruct in ``operators/reconstruct.py``, the sequence, the design jobs beside their
operators).

A job is made in the main thread from Blender data (``from_blender``: the
scene, images and settings become plain backend objects and numpy arrays),
runs the backend (``run`` synchronously, or ``start`` in a worker thread that
never touches ``bpy``), and is finished in the main thread again
(``finish``: results into Blender).  The operators poll a started job from a
modal timer; scripts and headless tests, where timers never fire, call
``run`` or ``start``/``wait`` and then ``finish`` themselves.

Only one job runs at a time (``active()``), and while it runs the operators
that would change what it reads refuse in their ``poll`` with the reason
(``refuse_while_running``).  A job notes the set-up it was made from (``bind``:
the scene and its set-up token); ``finish`` brings the result into that set-up
only, and says so in one line where it was replaced.  ``cancel()`` asks the
backend to stop at the next step; a cancelled reconstruction still returns its
last iterate, which ``finish`` loads like a finished one.  ``status()`` gives
the time left from measured step times (``estimate``).
"""
from __future__ import annotations

import threading
import time
import traceback
from pathlib import Path

import bpy

from ..backend.progress import Cancelled, Progress
from . import paths, sync

_active = None


def active():
    """The job started last, while it runs or waits to be finished."""
    return _active


def running():
    """The job running now (in its worker thread), else None."""
    job = _active
    return job if job is not None and job.running else None


def _set_active(job):
    global _active
    _active = job


def poll_message(cls, text: str) -> None:
    """The reason a greyed-out operator shows in its tooltip (Blender 4.0+)."""
    if hasattr(cls, "poll_message_set"):
        cls.poll_message_set(text)


def refuse_while_running(cls, uses: str) -> bool:
    """For ``poll``: True (refused, with the reason in the tooltip) while a job runs, as
    Blender greys out what would change a render in progress.  ``uses``: what of the job's
    the operator would change ("its set-up", "its images", ...)."""
    job = running()
    if job is None:
        return False
    poll_message(cls, f"{job.title} is running and uses {uses}: wait for it to finish, or Cancel it (Esc)")
    return True


def stop_all(timeout=0.2):
    """Cancel and forget the active job (unregister): waits a moment at most.  A worker still
    in the middle of a step stops at its next check (it touches no Blender data, so it may
    outlive the add-on); a cancelled reconstruction still commits its last iterate as a
    whole set."""
    job = _active
    if job is not None:
        job.cancel()
        job.wait(timeout)
    _set_active(None)


def output_dir(scene) -> Path:
    """Where results go (``paths.output_dir``)."""
    return paths.output_dir(scene)


# -- the set-up a job belongs to ----------------------------------------------------------------

def setup_identity(bl_scene) -> tuple[str, str]:
    """(scene name, set-up token) of the Blender scene: the token (``sync.setup_token``) is
    new whenever the set-up is replaced (a sample loaded, a scene file imported) and differs
    between files, so a job's result is brought only into the set-up it was made from."""
    return bl_scene.name, sync.setup_token(bl_scene)


def setup_scene(identity):
    """The Blender scene of ``identity`` if it is still there with the same set-up (renamed
    meanwhile: the one scene with that set-up), else None."""
    name, token = identity
    try:
        scenes = list(bpy.data.scenes)
    except (AttributeError, ReferenceError):
        return None
    same = [sc for sc in scenes if getattr(sc.flametomo, "setup_token", "") == token]
    named = [sc for sc in same if sc.name == name]
    return named[0] if named else (same[0] if len(same) == 1 else None)


class _SceneContext:
    """``context`` with another scene (a job finished while its scene was not the active one)."""

    def __init__(self, context, scene):
        self._context, self.scene = context, scene

    def __getattr__(self, name):
        return getattr(self._context, name)


# -- honest progress --------------------------------------------------------------------------

def estimate(history, now, weights=None) -> dict:
    """The total to show and the time left, from measured step times (a pure function: the
    job keeps ``history``, a test makes one up with a fake clock).

    ``history``: ``(time, done, total, phase, exact)`` records, the first the job's start
    (done 0), then one per step as the backend reports it.  ``phase`` groups steps of like
    cost; ``exact`` False says later steps may cost more than this phase's (their cost is
    not measured yet), so the time left is a lower bound.

    * ``total``: the largest total said so far: it is kept or grows, never jumps down;
    * ``eta``: with ``weights`` (known relative costs of the steps, in order) the time per
      unit of cost measured so far times the cost left; else the mean duration of the
      current phase's timed steps times the steps left.  The first step is not timed (it
      holds the set-up: building the models), so there is no estimate before the second;
      during a step the estimate counts down, but never below the steps not yet begun;
    * ``at_least``: True when ``eta`` is a lower bound and the total may grow (the last
      step's ``exact`` False)."""
    steps = [r for r in history if r[1] > 0]
    total = max([int(r[2]) for r in history] + [0])
    done = steps[-1][1] if steps else 0
    total = max(total, done)
    out = {"total": total, "done": done, "eta": None, "at_least": bool(steps) and not steps[-1][4]}
    if len(steps) < 2:
        return out
    t_last, phase = steps[-1][0], steps[-1][3]
    left = total - done
    if weights is not None and len(weights) >= total:
        cost_timed = float(sum(weights[steps[0][1]:done]))       # the steps after the first
        if cost_timed <= 0:
            return out
        rate = (t_last - steps[0][0]) / cost_timed
        upcoming = [float(w) * rate for w in weights[done:total]]
    else:
        durations = [b[0] - a[0] for a, b in zip(steps, steps[1:]) if b[3] == phase]
        if not durations:
            return out
        mean = sum(durations) / len(durations)
        upcoming = [mean] * left
    if upcoming:
        since = max(now - t_last, 0.0)
        out["eta"] = sum(upcoming[1:]) + max(upcoming[0] - since, 0.0)
    else:
        out["eta"] = 0.0
    return out


class Job:
    label = "job"

    def __init__(self, total: int):
        self.state = "ready"           # ready, running, finished, cancelled, failed, discarded, done
        self.error = None
        self.traceback = None
        self.result = None
        self.reports: list[tuple[str, str]] = []
        self.setup = None              # setup_identity() of the scene it was made from (bind)
        self._lock = threading.Lock()
        self._thread = None
        self._done, self._total, self._message = 0, total, ""
        self._started = None
        self._history: list[tuple] = []
        self.progress = Progress(total, self.label, enabled=False, callback=self._on_step)

    @property
    def title(self) -> str:
        return self.label.capitalize()

    def bind(self, bl_scene):
        """Note the set-up the job reads (``finish`` brings the result into it only); returns the job."""
        self.setup = setup_identity(bl_scene)
        return self

    # -- progress (called from the worker) ----------------------------------------
    def phase(self, message: str) -> tuple[str, bool]:
        """(the phase of a step with this message, whether the steps to come cost what this
        phase's do): ``estimate``'s grouping.  One phase of like steps by default."""
        return "", True

    def step_weights(self):
        """Known relative costs of the steps, in order, or None (``estimate``)."""
        return None

    def _on_step(self, done, total, message):
        now = time.perf_counter()
        phase, exact = self.phase(message)
        with self._lock:
            self._done, self._total, self._message = done, total, message
            self._history.append((now, done, total, phase, exact))

    def _mark_started(self):
        self._started = time.perf_counter()
        with self._lock:
            self._history = [(self._started, 0, self._total, None, True)]

    def status(self, now=None) -> dict:
        """A snapshot for the UI: done, total (never going down), fraction, message, elapsed,
        eta (s, from measured step times: ``estimate``) and whether it is a lower bound."""
        with self._lock:
            done, message, history = self._done, self._message, list(self._history)
            if not history:                 # steps reported without start() (a stand-in job)
                history = [(0.0, 0, self._total, None, True)]
        now = time.perf_counter() if now is None else now
        elapsed = now - self._started if self._started else 0.0
        est = estimate(history, now, self.step_weights())
        total = est["total"]
        return {"done": done, "total": total, "fraction": min(done / total, 1.0) if total else 0.0,
                "message": message, "elapsed": elapsed, "eta": est["eta"], "at_least": est["at_least"],
                "state": self.state}

    def text(self) -> str:
        s = self.status()
        parts = [f"{self.title} {s['done']}/{s['total']}{'+' if s['at_least'] else ''}"]
        if s["message"]:
            parts.append(s["message"])
        if self.state == "running":
            if s["eta"] is not None:
                parts.append(f"{'more than ' if s['at_least'] else ''}{_seconds(s['eta'])} left")
            elif s["done"] < s["total"]:
                parts.append("timing the steps")
        if self.progress.cancelled and self.state == "running":
            parts.append("cancelling…")
        return ", ".join(parts)

    # -- running ----------------------------------------------------------------
    def work(self):
        raise NotImplementedError

    def run(self):
        """Run the backend in the calling thread; sets ``state``."""
        self.state = "running"
        if self._started is None:
            self._mark_started()
        try:
            self.result = self.work()
            self.state = "cancelled" if getattr(self.result, "cancelled", False) else "finished"
        except Cancelled:
            self.state = "cancelled"
        except Exception as e:                      # reported by finish() in the main thread
            self.error = f"{type(e).__name__}: {e}" if not str(e) else str(e)
            self.traceback = traceback.format_exc()
            self.state = "failed"
        return self

    def start(self):
        """Run in a worker thread; poll ``running``/``status()``, then call ``finish``."""
        if _active is not None and _active.running:
            raise RuntimeError(f"a {_active.label} job is already running")
        _set_active(self)
        self.state = "running"
        self._mark_started()
        self._thread = threading.Thread(target=self.run, name=f"flametomo-{self.label}", daemon=True)
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self.state == "running"

    def wait(self, timeout=None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def cancel(self):
        self.progress.cancel()

    def finish(self, context) -> list[tuple[str, str]]:
        """Bring the results into Blender (main thread), into the set-up the job was made
        from only (``bind``): when that was replaced or closed meanwhile, the result is not
        loaded and one report says so (the files written stay).  Returns [(level, message)]
        for ``Operator.report``; the job is done afterwards."""
        if self.state == "failed":
            self.reports.append(("ERROR", f"{self.label} failed: {self.error}"))
        elif self.result is None:
            self.reports.append(("WARNING", f"{self.label} cancelled before a result"))
        else:
            target = context.scene if self.setup is None else setup_scene(self.setup)
            if target is None:
                self.reports.append(("WARNING", self.discarded_text()))
                self.state = "discarded"
            else:
                if target != context.scene:
                    context = _SceneContext(context, target)
                try:
                    with sync.all_or_nothing():         # nothing half-made when bringing it in fails
                        self.apply(context)
                except Exception as e:
                    self.traceback = traceback.format_exc()
                    self.reports.append(("ERROR", f"{self.label}: {e}"))
                    self.state = "failed"
        if _active is self:
            _set_active(None)
        if self.state not in ("failed", "discarded"):
            self.state = "done" if self.state == "finished" else self.state
        return self.reports

    def discarded_text(self) -> str:
        out_dir = getattr(self, "out_dir", None)
        where = f"; its files stay in {paths.describe(out_dir)}" if out_dir is not None else ""
        return (f"{self.title}: result not loaded: the set-up it was started on (scene {self.setup[0]!r}) was "
                f"replaced or closed while it ran{where}")

    def apply(self, context):
        raise NotImplementedError


def _seconds(s: float) -> str:
    """12 s, 3 min 5 s, 1 h 2 min."""
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


def backend_args(scene) -> tuple[str, str | None]:
    """(back-end, device) of the scene's settings, as a job passes them on."""
    s = scene.flametomo
    return s.backend, (s.device or None)
