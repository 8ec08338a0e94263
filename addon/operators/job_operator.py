"""What the operators share: ``JobOperator``, the base of every operator that runs a job
(Simulate, Reconstruct, Evaluate Set-up, ...), and ``Locked``, which greys an operator out
while a job uses what it would change."""
from __future__ import annotations

from ...backend.scene.scene import SceneError
from .. import jobs


def report_all(op, reports):
    for level, text in reports:
        op.report({level}, text)


def redraw(context):
    wm = context.window_manager
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type in ("VIEW_3D", "STATUSBAR", "IMAGE_EDITOR"):
                area.tag_redraw()


class Locked:
    """``poll`` refuses while a job runs that uses what the operator changes (``uses``), with
    the reason in the tooltip, as Blender greys out what would change a render in progress."""

    uses = "its set-up (cameras, volume, scene file)"

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, cls.uses)


class JobOperator:
    """Shared by simulate/reconstruct: ``execute`` runs synchronously (scripts, tests);
    ``invoke`` runs a worker thread polled by a modal timer, Esc cancels."""

    _timer = None
    _job = None

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "the compute device (one job at a time)")

    def make_job(self, context):
        raise NotImplementedError

    def _make(self, context):
        try:
            job = self.make_job(context)
        except (SceneError, ValueError, RuntimeError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return None
        return job if job.setup is not None else job.bind(context.scene)

    def execute(self, context):
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        job.run()
        reports = job.finish(context)
        report_all(self, reports)
        return {"CANCELLED"} if job.state in ("failed", "discarded") else {"FINISHED"}

    def invoke(self, context, event):
        job = self._make(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.start()
        except RuntimeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self._job = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        redraw(context)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            redraw(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        redraw(context)
        if job.running:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        report_all(self, job.finish(context))
        redraw(context)
        return {"CANCELLED"} if job.state in ("failed", "discarded") else {"FINISHED"}

    def cancel(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._job is not None:
            self._job.cancel()
