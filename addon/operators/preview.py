"""The Preview operator: the model cameras' images, quick (``addon.preview`` keeps the
session and the live preview), the chosen camera's beside its Cycles view."""
from __future__ import annotations

import bpy

from ...backend.scene.scene import SceneError
from .. import jobs, preview, sync


class FLAMETOMO_OT_preview(bpy.types.Operator):
    """Simulate the cameras' images quickly (only cameras changed since the last preview are
    imaged again) and show the chosen camera's beside its Cycles view"""
    bl_idname = "flametomo.preview"
    bl_label = "Preview"
    bl_options = {"REGISTER", "UNDO"}

    camera: bpy.props.StringProperty(name="Camera", default="",
                                     description="The model camera to show (object name); empty: the active one, "
                                                 "else the scene camera")

    @classmethod
    def poll(cls, context):
        return not jobs.refuse_while_running(cls, "the compute device (one job at a time)")

    def execute(self, context):
        scene = context.scene
        try:
            result = preview.preview(scene)
        except SceneError as e:
            self.report({"ERROR"}, f"Preview: {e}")
            return {"CANCELLED"}
        ob = scene.objects.get(self.camera) if self.camera else (sync.camera_for(context.active_object)
                                                                   or sync.camera_for(scene.camera))
        if ob is not None and ob.flametomo.role == "CAMERA":
            preview.show_beside(context, ob)
        t = result.timings
        self.report({"INFO"}, f"previewed {', '.join(result.changed) or 'nothing new'} in {t['total_s']:.2f} s "
                              f"(build {t['build_s']:.2f} s, projection {t['projection_s']:.2f} s)")
        return {"FINISHED"}
