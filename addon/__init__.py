"""The Blender face of the backend: properties, operators, panels.

``register()`` and ``unregister()`` are idempotent: registering twice is a no-op,
unregistering what is not registered is a no-op, and unregistering removes every
class, property, menu entry and running job it added.
"""
from __future__ import annotations

import bpy

from . import calibrate, checks, design_ops, jobs, ops, panels, paths, preview, props, sequence_ops

CLASSES = (
    props.FLAMETOMO_PG_camera,
    props.FLAMETOMO_PG_volume,
    props.FLAMETOMO_PG_object,
    props.FLAMETOMO_PG_scene,
    *ops.CLASSES,
    *sequence_ops.CLASSES,
    *preview.CLASSES,
    *calibrate.CLASSES,
    *panels.CLASSES,
    *design_ops.CLASSES,               # its panel is a child of panels' main one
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
    props.attach()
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
    props.detach()
    for cls in reversed(CLASSES):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    checks.clear_cache()
    from ..backend.model.backends.assembled import cache as matrix_cache
    matrix_cache.BACKGROUND_WRITES = True
    _registered = False
