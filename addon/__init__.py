"""The Blender face of the backend: properties, operators, panels.

The map of the add-on (each module imports only the ones below it, and the backend):

* ``__init__``: ``CLASSES``, every class the add-on registers, in order; ``register()``,
  ``unregister()``.
* ``panels``: every panel and menu (the sidebar tab, the Add and File menus, the status bar).
* ``operators/``: the operators, one module per area (set-up, images and reconstruction,
  sequence, preview, calibration, design) and ``job_operator``, their shared bases.
* ``properties``: every PropertyGroup (what a saved .blend holds).
* ``jobs``: background jobs (a worker thread each) and their progress.
* ``preview``, ``results``, ``checks``: the preview session, result volumes and isosurfaces,
  the panel's warnings.
* ``sync``: Blender objects <-> backend scenes; ``drawing``: the meshes and materials it
  draws; ``schema_values``: single scene-file values <-> property values.
* ``paths``, ``units``: file names relative to the .blend, millimetres <-> scene units.

``register()`` and ``unregister()`` are idempotent: registering twice is a no-op,
unregistering what is not registered is a no-op, and unregistering removes every
class, property, menu entry and running job it added.
"""
from __future__ import annotations

import bpy

from . import checks, jobs, panels, paths, preview, properties
from .operators import calibrate, design, reconstruct, scene, sequence
from .operators import preview as preview_operators

# Property groups before what points at them, operators, then panels (a parent panel before
# its children, in the order the sidebar shows them) and menus; unregistered in reverse.
CLASSES = (
    properties.FLAMETOMO_PG_camera,
    properties.FLAMETOMO_PG_volume,
    properties.FLAMETOMO_PG_occluder,
    properties.FLAMETOMO_PG_object,
    properties.FLAMETOMO_PG_scene,
    scene.FLAMETOMO_OT_add_camera,
    scene.FLAMETOMO_OT_add_volume,
    scene.FLAMETOMO_OT_add_occluder,
    scene.FLAMETOMO_OT_load_sample_scene,
    scene.FLAMETOMO_OT_import_scene,
    scene.FLAMETOMO_OT_export_scene,
    reconstruct.FLAMETOMO_OT_simulate,
    reconstruct.FLAMETOMO_OT_reconstruct,
    reconstruct.FLAMETOMO_OT_cancel_job,
    reconstruct.FLAMETOMO_OT_import_images,
    reconstruct.FLAMETOMO_OT_check_opencl,
    scene.FLAMETOMO_OT_sync,
    reconstruct.FLAMETOMO_OT_view_image,
    reconstruct.FLAMETOMO_OT_keep_results,
    scene.FLAMETOMO_OT_render_through,
    sequence.FLAMETOMO_OT_reconstruct_sequence,
    sequence.FLAMETOMO_OT_load_sequence,
    preview_operators.FLAMETOMO_OT_preview,
    calibrate.FLAMETOMO_OT_calibrate_cameras,
    calibrate.FLAMETOMO_OT_calibrate_white,
    design.FLAMETOMO_OT_evaluate_setup,
    design.FLAMETOMO_OT_optimize_placement,
    panels.FLAMETOMO_PT_main,
    panels.FLAMETOMO_PT_camera,
    panels.FLAMETOMO_PT_occluder,
    panels.FLAMETOMO_PT_volume,
    panels.FLAMETOMO_PT_simulate,
    panels.FLAMETOMO_PT_reconstruct,
    panels.FLAMETOMO_PT_design,
    panels.FLAMETOMO_MT_samples,
    panels.FLAMETOMO_MT_add,
)

_registered = False


def _expose_bundled_modules():
    """Blender 4.4+ hides its openvdb / OpenImageIO bindings until asked for them."""
    fn = getattr(bpy.utils, "expose_bundled_modules", None)
    if fn is not None:
        try:
            fn()
        except Exception:
            pass


def register():
    global _registered
    if _registered:
        return
    _expose_bundled_modules()
    # Blender's screen operators crashed now and then while the matrix cache's writer thread ran
    # beside them (bpy 5.0, Preview's area split): the cache files are written by the thread that
    # built the matrix instead (the main thread, or a job's worker)
    from ..backend.model.backends.assembled import cache as matrix_cache
    matrix_cache.BACKGROUND_WRITES = False
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.attach()
    panels.attach()
    paths.attach()
    preview.attach()
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    jobs.stop_all()
    preview.detach()
    paths.detach()
    panels.detach()
    properties.detach()
    for cls in reversed(CLASSES):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    checks.clear_cache()
    from ..backend.model.backends.assembled import cache as matrix_cache
    matrix_cache.BACKGROUND_WRITES = True
    _registered = False
