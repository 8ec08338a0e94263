"""Preview: the model cameras' simulated images, quick, beside the Cycles view (the
operator is ``operators/preview.py``).

One ``backend.preview.PreviewSession`` per back-end and device lives as long as the add-on:
it keeps the compiled programs, the source volume and each camera's model, so a preview
after moving one camera builds and images only that camera.  The images go to
``<camera>.preview`` (packed into the .blend, like simulations).

Live preview (the scene's *Live Preview* setting): a ``depsgraph_update_post`` handler
notes that a model camera (or the volume) changed (``note_change``); a timer calls
``live_tick`` until the edits have paused for ``DEBOUNCE_S`` (a transform being dragged
keeps updating, so the preview comes once it ends) and then previews once.  The ``bpy``
module runs no timers: tests call ``note_change`` and ``live_tick`` themselves.
"""
from __future__ import annotations

import time

import bpy

from ..backend.scene.scene import SceneError
from . import jobs, results, sync

DEBOUNCE_S = 0.4
SUFFIX = ".preview"

_sessions: dict = {}                   # (backend, device) -> PreviewSession
_pending: dict = {"since": None, "scene": None}


def session(backend: str, device=None):
    from ..backend.preview import PreviewSession
    key = (backend, device or None)
    if key not in _sessions:
        _sessions.clear()              # one at a time: a session holds its models' memory
        _sessions[key] = PreviewSession(backend, device or None)
    return _sessions[key]


def clear():
    _sessions.clear()
    _pending.update(since=None, scene=None)


def preview(bl_scene, cameras=None):
    """Preview ``cameras`` (object or model names; default all) of the Blender scene; returns
    the backend ``Preview``.  Bad set-ups raise ``SceneError`` (one line)."""
    from ..backend.model.backends.opencl import OpenCLUnavailable
    from ..backend.model.resources import ResourceError
    scene = sync.scene_from_blender(bl_scene)
    s = bl_scene.flametomo
    try:
        result = session(s.backend, s.device).preview(scene, cameras)
    except (ResourceError, ValueError, OpenCLUnavailable) as e:
        raise SceneError(str(e)) from None
    except Exception as e:                   # a driver that fails after its probe passed
        if type(e).__module__.split(".")[0] != "pyopencl":
            raise
        raise SceneError(f"the OpenCL device failed ({' '.join(str(e).split())[:200]}); Check OpenCL probes the "
                         f"devices again, or set Device to 'host'") from None
    for name in result.changed:
        img = results.array_to_image(name + SUFFIX, result.images[name])
        img["flametomo_preview_s"] = result.timings["total_s"]
    return result


def show_beside(context, ob) -> bool:
    """Show ``ob``'s preview in an Image Editor beside a 3D view looking through ``ob``
    (rendered shading: the Cycles view of that camera); a 3D view is split when the screen
    has no Image Editor.  False where there is no window (headless)."""
    img = bpy.data.images.get(sync.model_name(ob) + SUFFIX)
    window = getattr(context, "window", None)
    screen = window.screen if window is not None else None
    if img is None or screen is None:
        return False
    context.scene.camera = ob
    view = next((a for a in screen.areas if a.type == "VIEW_3D"), None)
    editor = next((a for a in screen.areas if a.type == "IMAGE_EDITOR"), None)
    if editor is None and view is not None:
        before = {a.as_pointer() for a in screen.areas}
        try:
            with context.temp_override(window=window, screen=screen, area=view):
                bpy.ops.screen.area_split(direction="VERTICAL", factor=0.5)
        except RuntimeError:                   # a screen that cannot be split: the image is still made
            pass
        editor = next((a for a in screen.areas if a.as_pointer() not in before), None)
        if editor is not None:
            editor.type = "IMAGE_EDITOR"
    if view is not None:
        space = view.spaces.active
        space.region_3d.view_perspective = "CAMERA"
        space.shading.type = "RENDERED"
        view.tag_redraw()
    if editor is not None:
        editor.spaces.active.image = img
        editor.tag_redraw()
    return True


# -- live preview -------------------------------------------------------------------------------

def _watched(update) -> bool:
    """A depsgraph update that changes a preview: a model camera's, an occluder's or the
    volume's object (its transform or its settings)."""
    ob = update.id.original if isinstance(update.id, bpy.types.Object) else None
    return ob is not None and ob.flametomo.role in ("CAMERA", "OCCLUDER", "VOLUME")


def note_change(scene, now=None) -> None:
    """A watched change in ``scene``: the live preview waits for edits to pause."""
    _pending.update(since=time.monotonic() if now is None else now, scene=scene.name)


def live_tick(now=None) -> float | None:
    """The timer's step: once edits paused for ``DEBOUNCE_S``, preview the scene that changed
    (errors are printed: a half-built set-up must not stop the timer).  Returns the seconds
    to the next check, None when nothing is pending (the timer ends).  While a job runs the
    preview waits for it (one job at a time on the device)."""
    since, name = _pending["since"], _pending["scene"]
    if since is None:
        return None
    now = time.monotonic() if now is None else now
    if now - since < DEBOUNCE_S:
        return DEBOUNCE_S - (now - since)
    if jobs.running() is not None:          # one job at a time: preview once it has finished
        return 1.0
    _pending.update(since=None, scene=None)
    scene = bpy.data.scenes.get(name) if name else None
    if scene is not None and scene.flametomo.live_preview:
        try:
            preview(scene)
        except SceneError as e:
            print(f"Flame Tomography live preview: {e}")
    return None


@bpy.app.handlers.persistent
def _depsgraph_update_post(scene, depsgraph):
    if not scene.flametomo.live_preview or not any(_watched(u) for u in depsgraph.updates):
        return
    note_change(scene)
    if not bpy.app.timers.is_registered(live_tick):
        bpy.app.timers.register(live_tick, first_interval=DEBOUNCE_S)


def attach():
    detach()
    bpy.app.handlers.depsgraph_update_post.append(_depsgraph_update_post)


def detach():
    handlers = bpy.app.handlers.depsgraph_update_post
    for h in [h for h in handlers if getattr(h, "__name__", "") == _depsgraph_update_post.__name__
              and str(getattr(h, "__module__", "")).endswith(".addon.preview")]:
        handlers.remove(h)
    if bpy.app.timers.is_registered(live_tick):
        bpy.app.timers.unregister(live_tick)
    clear()

