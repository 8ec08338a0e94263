"""Every panel of the add-on: the "Flame Tomography" sidebar tab of the 3-D viewport (set-up,
camera, volume, simulate, reconstruct with its sequence box, design), the Add and File
menu entries, and job progress in the status bar."""
from __future__ import annotations

import json

import bpy

from ..backend.model.cameras import CAMERA_KINDS
from ..backend.scene import schema
from ..backend.scene.scene import SceneError
from . import checks, jobs, paths, results, sync

# by module, not by name: what they find (scipy, Dask) is looked up when a panel draws
from .operators import calibrate, design, sequence
from .operators.scene import SAMPLE_ITEMS
from .schema_values import excluded_item, kind_class, kind_id, replaced_choice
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


def _lenslet_icon():
    return "LIGHTPROBE_GRID" if bpy.app.version >= (4, 1, 0) else "OUTLINER_OB_LIGHTPROBE"


def _kind_icon(kind) -> str:
    """Cameras with a microlens array get the lenslet-grid icon."""
    return _lenslet_icon() if schema.applies(schema.MICROLENS_ARRAY, kind) else "CAMERA_DATA"


def _add_camera_buttons(layout, label=lambda name: name.replace("_", " ").title()):
    for name, kind in CAMERA_KINDS.items():
        layout.operator("flametomo.add_camera", text=label(name), icon=_kind_icon(kind)).kind = kind_id(kind)


def _shown(f: schema.Field, holder) -> bool:
    """Whether the panel draws ``f``: its ``shown_if`` holds, and a field that replaces a
    choice (the phantom's file) only while that choice is picked."""
    if f.shown_if is not None:
        key, values = f.shown_if
        if getattr(holder, schema.prop_name(schema.field_at(f.section, f.table, key))) not in values:
            return False
    replaced = replaced_choice(f)
    return replaced is None or getattr(holder, schema.prop_name(replaced)) == excluded_item(replaced)


def draw_fields(layout, holder, flds):
    """The Blender properties of ``flds`` on ``holder``, in table order, in one column."""
    col = layout.column(align=True)
    for f in flds:
        if f.in_blender and _shown(f, holder):
            col.prop(holder, schema.prop_name(f))
    return col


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
        _add_camera_buttons(col.row(align=True))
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
        layout.prop(c, schema.prop_name(schema.KIND))
        kind = kind_class(c)
        for t in sorted(schema.sub_tables("camera"), key=lambda t: bool(t.label)):   # boxes last
            if not schema.applies(t, kind):
                continue
            box = layout
            if t.label:                                   # the microlens array, the measurement
                box = layout.box()
                box.label(text=t.label, icon=_TABLE_ICONS.get(t.key, lambda: "NONE")())
            before, after = _TABLE_EXTRAS.get(t.key, (None, None))
            if before is not None:
                before(box, ob, c)
            draw_fields(box, c, schema.fields("camera", t.key))
            if after is not None:
                after(box, ob, c)


def _lenslet_notes(box, ob, c):
    mla = sync.mla_object(ob)
    if mla is not None and "lenslets" in mla.data:
        drawn, total = mla.data["lenslets"], mla.data.get("lenslets_total", mla.data["lenslets"])
        box.label(text=f"{drawn} lenslets" if drawn == total else f"about {total} lenslets; the central {drawn} drawn")
    for w in checks.microimages(ob):
        _wrapped(box, w)
    if mla is not None:
        missing = calibrate.white_calibration_missing()
        if missing:
            _wrapped(box, missing, icon="INFO")
        else:
            box.operator("flametomo.calibrate_white", icon="IMAGE_DATA").camera = ob.name


def _image_pointer(box, ob, c):
    box.prop(c, "image")


def _view_image(box, ob, c):
    if c.image is not None:
        box.operator("flametomo.view_image").image = c.image.name
    box.operator("flametomo.render_through", icon="RESTRICT_RENDER_OFF").camera = ob.name


# Per sub-table of [[camera]]: the box icon, and what the panel draws before/after its fields.
_TABLE_ICONS = {"microlens_array": _lenslet_icon, "measurement": lambda: "IMAGE_DATA"}
_TABLE_EXTRAS = {"microlens_array": (None, _lenslet_notes), "measurement": (_image_pointer, _view_image)}


class FLAMETOMO_PT_occluder(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_occluder"
    bl_label = "Occluder"
    bl_parent_id = "FLAMETOMO_PT_main"

    @classmethod
    def poll(cls, context):
        ob = context.active_object
        return ob is not None and ob.flametomo.role == "OCCLUDER"

    def draw(self, context):
        layout = self.layout
        ob = context.active_object
        p = ob.flametomo.occluder
        layout.label(text=ob.name, icon="MESH_PLANE")
        if ob.parent is None:
            layout.prop(p, "camera")
        draw_fields(layout, p, schema.fields("camera", schema.OCCLUDER.key))
        cam = ob.parent if ob.parent is not None else p.camera
        if cam is not None:
            try:
                table = sync.occluder_dict(ob, cam, context.scene)
            except SceneError as e:
                _wrapped(layout, str(e), icon="ERROR")
            else:
                layout.label(text=f"{table['distance']:g} mm from {cam.name}'s lens "
                                  f"({'in front' if table['distance'] > 0 else 'inside the camera'})")
        _wrapped(layout, "Move, turn (about its Z) and scale the plane to place and size the opening", icon="INFO")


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
        draw_fields(layout, v, schema.fields("volume"))
        extent = [n * s for n, s in zip(v.shape, v.voxel_size)]
        layout.label(text="Size " + " × ".join(f"{e:g}" for e in extent) + " mm")
        layout.prop(ob, "location", text="Centre")
        draw_fields(layout, v, schema.fields("phantom"))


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
        note = paths.output_note(context.scene)
        if note:
            _wrapped(layout, note, icon="INFO")
        for note in checks.module_notes():
            _wrapped(layout, note, icon="INFO")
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
        row = layout.row(align=True)
        row.operator("flametomo.preview", icon="HIDE_OFF")
        row.prop(s, "live_preview", toggle=True)
        layout.operator("flametomo.import_images", icon="IMAGE_DATA")
        layout.operator("flametomo.calibrate_cameras", icon="CAMERA_DATA")
        sims = [img for img in bpy.data.images if img.name.endswith((".sim", ".measured", ".preview"))]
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
        draw_fields(layout, s, schema.fields("reconstruction"))
        job = jobs.active()
        if job is not None and job.label == "reconstruct" and job.running:
            _progress(layout, job)
            layout.operator("flametomo.cancel_job", text="Cancel (keep last iterate)", icon="CANCEL")
        else:
            layout.operator("flametomo.reconstruct", icon="VOLUME_DATA")
        draw_sequence(layout, s, job)
        col = layout.column(align=True)
        col.prop(s, "iso_fractions")
        col.prop(s, "emission_strength")
        col.prop(s, "render_camera")
        notes = results.result_notes(context.scene)
        for w in notes:
            _wrapped(layout, w)
        if notes and bpy.data.filepath:
            layout.operator("flametomo.keep_results", icon="FILE_TICK")


def draw_sequence(layout, s, job):
    """The Sequence box of the Reconstruct panel."""
    box = layout.box()
    box.label(text="Sequence", icon="SEQUENCE")
    col = box.column(align=True)
    for f in schema.fields("sequence"):
        col.prop(s, schema.prop_name(f))
    if job is not None and job.label == sequence.ReconstructSequenceJob.label and job.running:
        box.label(text=job.text())
        box.operator("flametomo.cancel_job", text="Cancel (keep the frames written)", icon="CANCEL")
    else:
        row = box.row(align=True)
        row.enabled = bool(s.sequence_pattern)
        row.operator("flametomo.reconstruct_sequence", icon="RENDER_ANIMATION")
        if not sequence.have_dask():
            box.label(text="Needs Dask in Blender's Python (see the operator's message)", icon="INFO")
    box.operator("flametomo.load_sequence", icon="FILE_FOLDER")


# -- Design ----------------------------------------------------------------------------------------

SUMMARY_ROWS = (("seen_by_1", "Seen by ≥ 1", "pct"), ("seen_by_2", "Seen by ≥ 2", "pct"),
                ("seen_by_3", "Seen by ≥ 3", "pct"), ("fwhm_x_median_mm", "FWHM x median", "mm"),
                ("fwhm_y_median_mm", "FWHM y median", "mm"), ("fwhm_z_median_mm", "FWHM z median", "mm"),
                ("fwhm_depth_median_mm", "Depth FWHM median", "mm"), ("fwhm_depth_worst_mm", "Depth FWHM worst", "mm"),
                ("noise_median", "Noise median", "pct"), ("seconds_per_iteration", "Time per iteration", "s"))


def summary_rows(scene) -> list[tuple[str, str]]:
    """(label, value) rows of the last evaluation's summary (empty before one)."""
    try:
        s = json.loads(scene.flametomo.design_summary or "{}")
    except ValueError:
        return []
    out = []
    for key, label, unit in SUMMARY_ROWS:
        v = s.get(key)
        if v is None:
            continue
        out.append((label, f"{100 * v:.1f} %" if unit == "pct" else f"{v:.2f} {unit}"))
    return out


def _draw_design(layout, context):
    s = context.scene.flametomo
    box = layout
    row = box.row(align=True)
    row.prop(s, "design_points")
    row.prop(s, "design_blur_pixels")
    job = jobs.active()
    if job is not None and job.label in ("evaluate", "optimize") and job.running:
        box.label(text=job.text(), icon="TIME")
        box.operator("flametomo.cancel_job", icon="CANCEL")
    else:
        box.operator("flametomo.evaluate_setup", icon="VIEWZOOM")
        col = box.column(align=True)
        col.prop(s, "design_on", expand=True)
        col.prop(s, "design_min_separation")
        row = col.row(align=True)
        row.prop(s, "design_budget")
        row.prop(s, "design_confirm")
        op = col.operator("flametomo.optimize_placement", icon="ORIENTATION_GIMBAL")
        op.on, op.min_separation = s.design_on, s.design_min_separation
        op.budget, op.confirm = s.design_budget, s.design_confirm
        if not design.have_scipy():
            box.label(text="No scipy: Evaluate Set-up and Reconstruct run matrix-free (slow, minutes "
                           "instead of seconds); Optimize needs it", icon="INFO")
    rows = summary_rows(context.scene)
    if rows:
        col = box.column(align=True)
        for label, value in rows:
            r = col.row()
            r.label(text=label)
            r.label(text=value)
    for ob in design.design_objects(context.scene, "DESIGN"):
        node = design.legend_ramp(ob)
        lo, hi = ob.get("flametomo_range", (0.0, 1.0))
        grid = ob.get("flametomo_grid", "")
        sub = box.column(align=True)
        sub.prop(ob, "hide_viewport", text=f"{grid}: {lo:.2f} – {hi:.2f} {design.UNITS.get(grid, '')}",
                 invert_checkbox=True)
        if node is not None:
            sub.template_color_ramp(node, "color_ramp")


class FLAMETOMO_PT_design(_Panel, bpy.types.Panel):
    bl_idname = "FLAMETOMO_PT_design"
    bl_label = "Design"
    bl_parent_id = "FLAMETOMO_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        _draw_design(self.layout, context)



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
        _add_camera_buttons(layout, lambda name: name.replace("_", "-").title() + " Camera")
        layout.operator("flametomo.add_volume", text="Voxel Volume", icon="MESH_CUBE")
        layout.operator("flametomo.add_occluder", text="Occluder", icon="MESH_PLANE")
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
