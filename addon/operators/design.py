"""Designing a set-up in Blender: *Evaluate Set-up* and *Optimize Placement* (docs/design.md),
thin faces over ``backend.design``.

Evaluate Set-up runs ``design.evaluate`` as a job (progress, Esc cancels) and writes its
volumes (``coverage``, ``max_angle``, ``fwhm_x/y/z``, ``fwhm_depth``, ``noise``) as grids of
one VDB file, ``design/design.vdb`` in the output folder (its name kept relative to the
.blend, so a moved project folder still finds it).  ``DESIGN_SHOWN`` of them come back as
Volume objects with a colour-ramp material (the panel draws the ramp and its range as the
legend); each camera's in-focus slab (``Coverage.slabs``) is a thin wire box along its
axis; the summary (one column of the ``design`` table) is kept in the scene for the panel.

Optimize Placement runs ``placement.optimize`` as a job and moves the chosen cameras (one
undo step).  It needs scipy, which Blender's Python may lack: the operator then says how to
get it, and nothing else of the add-on needs scipy at import.
"""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from ...backend.scene.scene import SceneError
from .. import drawing, jobs, paths, sync
from ..units import mm_per_unit
from .job_operator import JobOperator

COLLECTION = "Flame Tomography Design"
VDB_NAME = "design.vdb"
DESIGN_FILES = (VDB_NAME, "design.json")         # the job's output set (backend/files/output_set.py)
DESIGN_SHOWN = ("coverage", "fwhm_depth")        # grids that become objects (the file holds them all)
UNITS = {"coverage": "cameras", "max_angle": "°", "fwhm_x": "mm", "fwhm_y": "mm", "fwhm_z": "mm",
         "fwhm_depth": "mm", "noise": "of the flame"}
SCIPY_FIX = (f"install it into this Blender's Python: {sys.executable} -m pip install scipy; or run "
             f"`flame-tomography design optimize SCENE --move ...` outside Blender and import the scene it writes")


def have_scipy() -> bool:
    return importlib.util.find_spec("scipy") is not None


def design_objects(scene, role=None) -> list:
    return [ob for ob in scene.objects if ob.flametomo.role in ((role,) if role else ("DESIGN", "SLAB"))]


# -- Evaluate Set-up -----------------------------------------------------------------------------

class EvaluateJob(jobs.Job):
    """``design.evaluate`` of the Blender set-up; the volumes to ``out_dir/design.vdb``."""

    label = "evaluate"

    def __init__(self, scene, out_dir, points=27, blur_pixels=2.0, backend="opencl", device=None):
        self.scene, self.out_dir = scene, Path(out_dir)
        self.points, self.blur_pixels = points, blur_pixels
        self.backend, self.device = backend, device
        # the footprints are the steps known at the start: the backend raises the total by the
        # solves once it has grouped the points (a total said is never taken back)
        super().__init__(points)

    @classmethod
    def from_blender(cls, bl_scene):
        from ...backend.design.resolution import check_design_scene
        from .. import checks
        scene = sync.scene_from_blender(bl_scene)
        check_design_scene(scene)
        if not checks.have_module("openvdb"):
            raise SceneError(f"Evaluate Set-up writes its volumes as VDB: this Blender has no openvdb module "
                             f"({checks.module_fix('openvdb')}); or run `flame-tomography design SCENE` outside")
        s = bl_scene.flametomo
        backend, device = jobs.backend_args(bl_scene)
        return cls(scene, jobs.output_dir(bl_scene) / "design", s.design_points, s.design_blur_pixels,
                   backend, device).bind(bl_scene)

    def phase(self, message):
        """Footprints (cheap, one per point), then the solves (two per group of points, each a
        conjugate-gradient run): during the footprints the solves are not timed yet, so the
        time left is a lower bound; their number is known (and the total grows to it) once
        the points are grouped."""
        if message.startswith("footprint"):
            return "footprint", False
        return "solve", True

    def work(self):
        from ...backend.design import resolution as design
        from ...backend.files.io import write_json, write_vdb_grids
        from ...backend.files.output_set import open_outputs
        backend = "auto" if self.backend == "opencl" else self.backend
        cov = design.coverage(self.scene, self.blur_pixels)
        notes = design.coverage_warnings(cov)
        # the folder is checked (writable, not in use) before the work; design.vdb and
        # design.json replace the old pair as a whole (backend/files/output_set.py)
        with open_outputs(self.out_dir, DESIGN_FILES) as outset:
            ev = design.evaluate(self.scene, self.points, self.blur_pixels, progress=self.progress, backend=backend,
                                 device=self.device, coverage_of=cov)
            self.volumes = ev.volumes()
            grid = self.scene.volume
            if write_vdb_grids(outset.path(VDB_NAME), self.volumes, grid.voxel_size, grid.center):
                outset.add(VDB_NAME)
            outset.write("design.json", lambda p: write_json(p, {"summary": ev.summary(),
                                                                 "coverage": ev.coverage.summary(),
                                                                 "warnings": notes}))
            outset.commit()
        self.summary = {k: v for k, v in ev.summary().items() if not isinstance(v, dict)}
        self.summary["timings_s"] = {k: round(float(v), 3) for k, v in ev.timings.items()}
        self.slabs = dict(ev.coverage.slabs)
        self.reports += [("WARNING", w) for w in notes]
        return ev

    def apply(self, context):
        scene = context.scene
        old = design_objects(scene)
        with sync.replacing(old):
            coll = sync.ensure_collection(scene, COLLECTION)
            for name in DESIGN_SHOWN:
                _design_volume(scene, coll, self.out_dir / VDB_NAME, name, self.volumes[name])
            for cam in self.scene.cameras:
                if self.slabs.get(cam.name):
                    _slab(scene, coll, cam, self.slabs[cam.name], self.scene.volume)
        scene.flametomo.design_summary = json.dumps(self.summary)
        t = self.summary["timings_s"]
        self.reports.append(("INFO", f"evaluated in {t['total_s']:.1f} s: worst depth FWHM "
                                     f"{self.summary.get('fwhm_depth_worst_mm') or float('nan'):.1f} mm; files in "
                                     f"{paths.describe(self.out_dir)}"))
        if not have_scipy():                 # the slow path, said with what it costs
            self.reports.append(("WARNING", "evaluated matrix-free: this Blender's Python has no scipy for the "
                                            "cameras' assembled matrices (minutes instead of seconds); "
                                            + SCIPY_FIX))


def _design_volume(scene, coll, vdb_path: Path, grid: str, values):
    """A Volume object showing grid ``grid`` of ``vdb_path`` through a colour ramp over its range."""
    import numpy as np
    lo, hi = float(np.min(values)), float(np.max(values))
    hi = hi if hi > lo else lo + 1.0
    vol = bpy.data.volumes.new(f"Design {grid}")
    vol.filepath = paths.stored(vdb_path.resolve())
    if not vol.grids.load():
        raise RuntimeError(f"{vdb_path}: Blender cannot read the volume: {vol.grids.error_message}")
    if grid not in [g.name for g in vol.grids]:
        raise RuntimeError(f"{vdb_path}: no {grid!r} grid")
    ob = bpy.data.objects.new(f"Design {grid}", vol)
    coll.objects.link(ob)
    ob.flametomo.role = "DESIGN"
    k = 1.0 / mm_per_unit(scene)
    ob.scale = (k, k, k)                                     # the file's transform is in mm
    ob["flametomo_grid"] = grid
    ob["flametomo_range"] = [lo, hi]
    ob["flametomo_files"] = paths.stored(vdb_path.resolve().parent)
    vol.render.space = "WORLD"
    vol.materials.append(drawing.ramp_material(f"Design {grid}", grid, lo, hi))
    ob.hide_viewport = ob.hide_render = grid != DESIGN_SHOWN[-1]   # one shown at a time (the last)
    return ob


def legend_ramp(ob):
    """The colour-ramp node of a design volume's material (the panel's legend), or None."""
    mat = ob.data.materials[0] if ob.data and len(ob.data.materials) else None
    return mat.node_tree.nodes.get("legend") if mat and mat.node_tree else None


def _slab(scene, coll, cam, slab, grid):
    """A thin wire box along ``cam``'s axis from ``near`` to ``far`` mm, as wide as the volume."""
    import numpy as np
    from mathutils import Matrix

    from ...backend.model.rotation import look_at_rotation
    near, far = (float(v) for v in slab)
    side = float(np.max(grid.extent))
    k = 1.0 / mm_per_unit(scene)
    mesh = bpy.data.meshes.new(f"Slab {cam.name}")
    h = 0.5
    verts = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh.from_pydata(verts, [], faces)
    ob = bpy.data.objects.new(f"Slab {cam.name}", mesh)
    coll.objects.link(ob)
    ob.flametomo.role = "SLAB"
    R = look_at_rotation(cam.position, cam.look_at, cam.up)        # columns: right, up, toward the camera
    centre = np.asarray(cam.position, float) - R[:, 2] * (near + far) / 2
    m = Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = float(R[i, j])
    m.translation = [float(v) * k for v in centre]
    ob.matrix_world = m @ Matrix.Diagonal((side * k, side * k, (far - near) * k, 1.0))
    ob.display_type = "WIRE"
    ob.hide_render = True
    ob["flametomo_camera"] = cam.name
    ob["flametomo_slab_mm"] = [near, far]
    return ob


class FLAMETOMO_OT_evaluate_setup(JobOperator, bpy.types.Operator):
    """Predict the set-up's coverage and 3-D resolution (local impulse responses of the regularized
    reconstruction at sample points): volumes 'coverage' and 'fwhm_depth', each camera's in-focus slab,
    the summary in the panel; Esc cancels"""
    bl_idname = "flametomo.evaluate_setup"
    bl_label = "Evaluate Set-up"
    bl_options = {"REGISTER", "UNDO"}

    def make_job(self, context):
        return EvaluateJob.from_blender(context.scene)


# -- Optimize Placement ---------------------------------------------------------------------------

class OptimizeJob(jobs.Job):
    label = "optimize"

    def __init__(self, scene, move, on, min_separation, budget, metric, confirm, backend, device):
        self.scene, self.move, self.on = scene, move, on
        self.kw = {"min_separation": min_separation, "budget": budget, "metric": metric, "confirm": confirm}
        self.backend, self.device = backend, device
        super().__init__(budget + confirm + 1)

    def phase(self, message):
        """The search's cheap evaluations, then ``confirm`` full predictions (each far dearer):
        while searching, the time left is a lower bound."""
        if message == "confirm":
            return "confirm", True
        return "search", self.kw["confirm"] == 0

    def work(self):
        from ...backend.design.placement import optimize
        backend = "auto" if self.backend == "opencl" else self.backend
        return optimize(self.scene, self.move, on=self.on, backend=backend, device=self.device,
                        progress=self.progress, **self.kw)

    def apply(self, context):
        found = self.result
        cams = {sync.model_name(ob): ob for ob in sync.camera_objects(context.scene)}
        for name in found.angles:
            cam = found.scene.camera(name)
            sync.set_pose(cams[name], context.scene, cam.position, cam.look_at, cam.up)
        b, s = found.best, found.start
        conf = lambda e: f", {e['confirmed']:.2f} mm confirmed" if e and e.get("confirmed") is not None else ""  # noqa: E731
        was = f"{s['approximate']:.2f} mm{conf(s)} at the start, " if s else ""
        self.reports.append(("INFO", f"{found.metric}: {was}{b['approximate']:.2f} mm{conf(b)} now; moved "
                                     + ", ".join(f"{n} to azimuth {a[0]:.1f}°, elevation {a[1]:.1f}°"
                                                 for n, a in found.angles.items())))


def _metric_items(self, context):
    from ...backend.design.placement import METRICS
    return [(k, k.replace("_", " ").capitalize(), v) for k, v in METRICS.items()]


class FLAMETOMO_OT_optimize_placement(JobOperator, bpy.types.Operator):
    """Move the chosen cameras (on a ring or a sphere cap about the volume, distance kept, aimed at its
    centre) to where the predicted depth resolution is best; one undo step"""
    bl_idname = "flametomo.optimize_placement"
    bl_label = "Optimize Placement"
    bl_options = {"REGISTER", "UNDO"}

    move: StringProperty(name="Cameras", default="",
                         description="Cameras to move, comma-separated (empty: the selected model cameras)")
    on: EnumProperty(name="On", items=(("ring", "Ring", "Azimuth about the vertical, elevation kept"),
                                       ("cap", "Sphere cap", "Azimuth and elevation")),
                     description="Where the cameras may move")
    min_separation: FloatProperty(name="Min separation", default=10.0, min=0.0, max=179.0,
                                  description="Smallest angle between a moved camera's viewing direction and "
                                              "any other's (°)")
    budget: IntProperty(name="Budget", default=40, min=1, description="Cheap evaluations of the search")
    metric: EnumProperty(name="Metric", items=_metric_items, description="What the search makes smallest")
    confirm: IntProperty(name="Confirm", default=2, min=0,
                         description="Best candidates the full prediction confirms (besides the start)")

    @classmethod
    def poll(cls, context):
        if not have_scipy():
            jobs.poll_message(cls, f"needs scipy, which this Blender's Python lacks: {SCIPY_FIX}")
            return False
        return super().poll(context)

    def make_job(self, context):
        if not have_scipy():
            raise SceneError(f"Optimize Placement needs scipy, which this Blender's Python lacks: {SCIPY_FIX}")
        from ...backend.design.placement import check_request
        bl_scene = context.scene
        scene = sync.scene_from_blender(bl_scene)
        move = self.move or ",".join(sync.model_name(ob) for ob in sync.camera_objects(bl_scene)
                                     if ob.select_get())
        if not move:
            raise SceneError("Optimize Placement: select the model cameras to move, or name them (Cameras)")
        check_request(scene, move, self.on, self.budget, self.metric, self.min_separation)
        backend, device = jobs.backend_args(bl_scene)
        return OptimizeJob(scene, move, self.on, self.min_separation, self.budget, self.metric, self.confirm,
                           backend, device).bind(bl_scene)
