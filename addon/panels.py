"""The "Flame Tomography" sidebar tab of the 3-D viewport, Add and File menu entries,
and job progress in the status bar."""
from __future__ import annotations

import bpy

from . import checks, jobs, sync
from .ops import SAMPLE_ITEMS
from .units import mm_per_unit

CATEGORY = "Flame Tomography"


def _wrapped(layout, text, icon="ERROR", width=48):
    """A warning over several lines (panels do not wrap labels)."""
    col = layout.column(align=True)
    words, line, first = text.split(), "", True
    for w in words:
        if len(line) + len(w) + 1 > width and line:
            col.label(text=line, icon=icon if first else "BLANK1")
            line, first = w, False
        else:
            line = f"{line} {w}".strip()
    if line:
        col.label(text=line, icon=icon if first else "BLANK1")


def _progress(layout, job):
    s = job.status()
    if hasattr(layout, "progress"):                       # Blender 4.0+
        layout.progress(factor=s["fraction"], type="BAR", text=job.text())
    else:
        layout.label(text=job.text())


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = CATEGORY


class FLAMETOMO_PT_main(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_main"
    bl_label = "Flame Tomography"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        col = layout.column(align=True)
        row = col.row(align=True)
        row.operator("flametomo.add_camera", text="Single Lens", icon="CAMERA_DATA").kind = "SINGLE_LENS"
        row.operator("flametomo.add_camera", text="Plenoptic", icon="LIGHTPROBE_GRID"
                     if bpy.app.version >= (4, 1, 0) else "OUTLINER_OB_LIGHTPROBE").kind = "PLENOPTIC"
        col.operator("flametomo.add_volume", icon="MESH_CUBE")
        col = layout.column(align=True)
        col.menu("FLAMETOMO_MT_samples", icon="FILE_BLEND")
        row = col.row(align=True)
        row.operator("flametomo.import_scene", text="Import", icon="IMPORT")
        row.operator("flametomo.export_scene", text="Export", icon="EXPORT")
        layout.label(text=f"1 unit = {mm_per_unit(scene):g} mm", icon="DRIVER_DISTANCE")
        for w in checks.scene_warnings(scene):
            _wrapped(layout, w)


class FLAMETOMO_PT_camera(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_camera"
    bl_label = "Camera"
    bl_parent_id = "FLAMETOMO_PT_main"

    @classmethod
    def poll(cls, context):
        return sync.camera_for(context.active_object) is not None

    def draw(self, context):
        layout = self.layout
        ob = sync.camera_for(context.active_object)
        c = ob.flametomo.camera
        layout.label(text=f"{sync.model_name(ob)}", icon="OUTLINER_OB_CAMERA")
        layout.prop(c, "kind")
        col = layout.column(align=True)
        col.prop(c, "focal_length")
        col.prop(c, "lens_radius")
        if c.kind == "SINGLE_LENS":
            col.prop(c, "detector_distance")
        col = layout.column(align=True)
        col.prop(c, "pixels")
        col.prop(c, "pitch")
        col = layout.column(align=True)
        col.prop(c, "angular_basis")
        col.prop(c, "angular_samples")
        col.prop(c, "array_pitch")
        col.prop(c, "rotation_oversample")
        if c.kind == "PLENOPTIC":
            box = layout.box()
            box.label(text="Microlens array", icon="LIGHTPROBE_GRID" if bpy.app.version >= (4, 1, 0)
                      else "OUTLINER_OB_LIGHTPROBE")
            col = box.column(align=True)
            col.prop(c, "mla_distance_from_lens")
            col.prop(c, "mla_distance_to_detector")
            col.prop(c, "mla_radius")
            col.prop(c, "mla_pitch")
            col.prop(c, "mla_focal_lengths", text="Focal lengths")
            col.prop(c, "mla_pattern")
            mla = sync.mla_object(ob)
            if mla is not None and "lenslets" in mla.data:
                drawn, total = mla.data["lenslets"], mla.data.get("lenslets_total", mla.data["lenslets"])
                box.label(text=f"{drawn} lenslets" if drawn == total else
                          f"about {total} lenslets; the central {drawn} drawn")
            for w in checks.microimages(ob):
                _wrapped(box, w)
        box = layout.box()
        box.label(text="Measurement", icon="IMAGE_DATA")
        box.prop(c, "image")
        box.prop(c, "measurement_image")
        box.prop(c, "measurement_weights")
        box.prop(c, "measurement_bayer")
        if c.image is not None:
            box.operator("flametomo.view_image").image = c.image.name


class FLAMETOMO_PT_volume(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_volume"
    bl_label = "Volume"
    bl_parent_id = "FLAMETOMO_PT_main"

    @classmethod
    def poll(cls, context):
        return sync.volume_object(context.scene) is not None

    def draw(self, context):
        layout = self.layout
        ob = sync.volume_object(context.scene)
        v = ob.flametomo.volume
        layout.label(text=ob.name, icon="MESH_CUBE")
        col = layout.column(align=True)
        col.prop(v, "shape")
        col.prop(v, "voxel_size")
        extent = [n * s for n, s in zip(v.shape, v.voxel_size)]
        layout.label(text="Size " + " × ".join(f"{e:g}" for e in extent) + " mm")
        layout.prop(ob, "location", text="Centre")
        col = layout.column(align=True)
        col.prop(v, "phantom")
        if v.phantom == "FILE":
            col.prop(v, "phantom_file")
        col.prop(v, "supersample")


class FLAMETOMO_PT_simulate(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_simulate"
    bl_label = "Simulate"
    bl_parent_id = "FLAMETOMO_PT_main"

    def draw(self, context):
        layout = self.layout
        s = context.scene.flametomo
        row = layout.row(align=True)
        row.prop(s, "backend", expand=True)
        if s.backend == "opencl":
            layout.prop(s, "device")
            ok, text = checks.opencl_status()
            if ok:
                layout.label(text=text, icon="CHECKMARK")
            else:
                _wrapped(layout, text)
                layout.operator("flametomo.check_opencl", icon="FILE_REFRESH")
        layout.prop(s, "output_dir")
        col = layout.column(align=True)
        col.prop(s, "use_noise")
        if s.use_noise:
            col.prop(s, "photons_per_unit")
            col.prop(s, "read_noise")
            col.prop(s, "seed")
        job = jobs.active()
        if job is not None and job.label == "simulate" and job.running:
            _progress(layout, job)
            layout.operator("flametomo.cancel_job", icon="CANCEL")
        else:
            layout.operator("flametomo.simulate", icon="RENDER_STILL")
        layout.operator("flametomo.import_images", icon="IMAGE_DATA")
        sims = [img for img in bpy.data.images if img.name.endswith((".sim", ".measured"))]
        if sims:
            col = layout.column(align=True)
            for img in sims:
                col.operator("flametomo.view_image", text=img.name, icon="IMAGE").image = img.name


class FLAMETOMO_PT_reconstruct(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_reconstruct"
    bl_label = "Reconstruct"
    bl_parent_id = "FLAMETOMO_PT_main"

    def draw(self, context):
        layout = self.layout
        s = context.scene.flametomo
        col = layout.column(align=True)
        col.prop(s, "iterations")
        col.prop(s, "beta")
        col.prop(s, "l1")
        col.prop(s, "potential")
        if s.potential != "quadratic":
            col.prop(s, "delta")
        col.prop(s, "subsets")
        col.prop(s, "estimate_gains")
        job = jobs.active()
        if job is not None and job.label == "reconstruct" and job.running:
            _progress(layout, job)
            layout.operator("flametomo.cancel_job", text="Cancel (keep last iterate)", icon="CANCEL")
        else:
            layout.operator("flametomo.reconstruct", icon="VOLUME_DATA")
        col = layout.column(align=True)
        col.prop(s, "iso_fractions")
        col.prop(s, "emission_strength")


class FLAMETOMO_MT_samples(bpy.types.Menu):
    bl_idname = "FLAMETOMO_MT_samples"
    bl_label = "Load Sample Scene"

    def draw(self, context):
        for ident, label, _ in SAMPLE_ITEMS:
            self.layout.operator("flametomo.load_sample_scene", text=label).name = ident


class FLAMETOMO_MT_add(bpy.types.Menu):
    bl_idname = "FLAMETOMO_MT_add"
    bl_label = "Flame Tomography"

    def draw(self, context):
        layout = self.layout
        layout.operator("flametomo.add_camera", text="Single-Lens Camera", icon="CAMERA_DATA").kind = "SINGLE_LENS"
        layout.operator("flametomo.add_camera", text="Plenoptic Camera", icon="CAMERA_DATA").kind = "PLENOPTIC"
        layout.operator("flametomo.add_volume", text="Voxel Volume", icon="MESH_CUBE")
        layout.separator()
        layout.menu("FLAMETOMO_MT_samples")


def _menu_add(self, context):
    self.layout.menu("FLAMETOMO_MT_add", icon="OUTLINER_OB_CAMERA")


def _menu_import(self, context):
    self.layout.operator("flametomo.import_scene", text="Flame Tomography Scene (.toml)")


def _menu_export(self, context):
    self.layout.operator("flametomo.export_scene", text="Flame Tomography Scene (.toml)")


def _status_bar(self, context):
    job = jobs.active()
    if job is not None and job.running:
        row = self.layout.row(align=True)
        _progress(row, job)
        row.operator("flametomo.cancel_job", text="", icon="CANCEL")


CLASSES = (FLAMETOMO_PT_main, FLAMETOMO_PT_camera, FLAMETOMO_PT_volume, FLAMETOMO_PT_simulate,
           FLAMETOMO_PT_reconstruct, FLAMETOMO_MT_samples, FLAMETOMO_MT_add)

MENUS = ((lambda: bpy.types.VIEW3D_MT_add, _menu_add), (lambda: bpy.types.TOPBAR_MT_file_import, _menu_import),
         (lambda: bpy.types.TOPBAR_MT_file_export, _menu_export), (lambda: bpy.types.STATUSBAR_HT_header, _status_bar))


def attach():
    for menu, fn in MENUS:
        menu().append(fn)


def detach():
    for menu, fn in MENUS:
        try:
            menu().remove(fn)
        except (ValueError, AttributeError):
            pass
