"""Every PropertyGroup of the add-on: the model's settings on cameras, the volume box and the scene.

The properties of scene-file fields are made from the schema table
(``backend/scene/schema.py``): name, help text, bounds, default and type come from
there; an optional number left out of the file (``None``) is 0 here.  What is
not in scene files (roles, images, pose bookkeeping, devices, noise, display)
is written out below.

Model lengths (focal lengths, radii, pitches, distances) are stored in
millimetres, as in scene files; where things sit in the 3-D scene (camera
poses, the volume's centre) comes from the objects themselves, in scene units
(``units.py`` converts).  Changing a setting re-syncs the Blender camera, the
microlens-array drawing or the volume box at once.
"""
from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    IntVectorProperty,
    PointerProperty,
    StringProperty,
)

from ..backend.scene import schema
from . import results, sync
from .schema_values import CAMERA_KIND_ITEMS, NONE_ITEM, excluded_item, format_numbers


def _path_options() -> set:
    """Blender 4.5+ warns when a file-name property without this option gets a ``//``
    (relative to the .blend) name, which is how the add-on keeps them (``paths.py``); older
    ones refuse the option when the class is registered, so a throwaway class tries it."""
    option = {"PATH_SUPPORTS_BLEND_RELATIVE"}
    probe = type("FLAMETOMO_PG_path_probe", (bpy.types.PropertyGroup,),
                 {"__annotations__": {"path": StringProperty(options=option)}})
    try:
        bpy.utils.register_class(probe)
    except (TypeError, ValueError):
        return set()
    bpy.utils.unregister_class(probe)
    return option


PATH_OPTIONS = _path_options()


def _sync_camera(self, context):
    sync.sync_camera(self.id_data, context.scene)


def _sync_volume(self, context):
    sync.sync_volume(self.id_data, context.scene)


def _sync_isosurfaces(self, context):
    results.update_isosurfaces(context.scene)


ROLES = (("NONE", "None", "Not part of the flame-tomography set-up"),
         ("CAMERA", "Camera", "A model camera"),
         ("MLA", "Microlens array", "The microlens array drawn behind a plenoptic camera's lens"),
         ("VOLUME", "Volume", "The voxel volume to reconstruct"),
         ("OCCLUDER", "Occluder", "A plane across a camera's light path (a port, a mesh, a bluff body, a mask)"),
         ("RESULT", "Result", "A reconstructed volume"),
         ("ISOSURFACE", "Isosurface", "An isosurface of a reconstructed volume"),
         ("VIEW", "View camera", "The camera that frames the reconstructed flame for rendering"),
         ("DESIGN", "Design volume", "A predicted coverage or resolution volume (Evaluate Set-up)"),
         ("SLAB", "In-focus slab", "The depth range a camera holds in focus (Evaluate Set-up)"))

# -- properties of scene-file fields, from the schema table ----------------------------------

POSITIVE_MIN = 1e-12        # Blender's lower bound of a field that must be > 0


def _choice_items(f: schema.Field):
    labels = f.choice_labels or tuple(str(c).capitalize() for c in f.choices)
    items = [(c, label, "") for c, label in zip(f.choices, labels)]
    if f.default is None:
        items.insert(0, (NONE_ITEM, "None", f.none_means))
    if f.excluded_by:
        other = schema.field_at(f.section, f.table, f.excluded_by)
        items.append((excluded_item(f), other.label, other.help))
    return items


def schema_property(f: schema.Field, update=None):
    """The Blender property of a scene-file field: its type, bounds, help text and the
    preset of the first camera kind it applies to (0 / "" / None: left out of the file)."""
    kw = dict(name=f.label, description=f.description)
    if update is not None:
        kw["update"] = update
    default = f.preset_for()
    if f.type == schema.NUMBER:
        kw.update(default=0.0 if default is None else float(default), precision=f.digits)
        if f.default is None or f.nonnegative:
            kw["min"] = 0.0
        elif f.positive:
            kw["min"] = POSITIVE_MIN
        return FloatProperty(**kw)
    if f.type == schema.INTEGER:
        kw["default"] = int(default)
        if f.minimum is not None:
            kw["min"] = f.minimum
        if f.soft_max is not None:
            kw["soft_max"] = f.soft_max
        return IntProperty(**kw)
    if f.type == schema.VECTOR:
        kw.update(size=f.size, default=tuple(default))
        if f.integers:
            return IntVectorProperty(**kw, **({"min": 1} if f.positive else {}))
        return FloatVectorProperty(**kw, precision=f.digits, **({"min": POSITIVE_MIN} if f.positive else {}))
    if f.type == schema.NUMBERS:
        return StringProperty(default=format_numbers(default), **kw)
    if f.type == schema.CHOICE:
        return EnumProperty(items=_choice_items(f), default=NONE_ITEM if default is None else default, **kw)
    if f.type == schema.PATH:
        return StringProperty(default=default or "", subtype="FILE_PATH", options=PATH_OPTIONS, **kw)
    if f.type == schema.STRING:
        return StringProperty(default=default or "", **kw)
    if f.type == schema.BOOLEAN:
        return BoolProperty(default=bool(default), **kw)
    raise TypeError(f"{f.path}: no Blender property for type {f.type!r}")


def schema_properties(sections, update=None) -> dict:
    """``{property name: property}`` of the fields of ``sections`` ((section, table) pairs,
    table ``...``: the section's own and single sub-tables) kept on Blender properties;
    ``update`` on the fields that change the drawing."""
    out = {}
    for section, table in sections:
        for f in schema.fields(section, table):
            if f.in_blender and (table is not ... or not schema.table(f.section, f.table).array):
                geometry = schema.table(f.section, f.table).geometry
                out[schema.prop_name(f)] = schema_property(f, update if geometry else None)
    return out


def _with_schema(cls, *sections, update=None):
    """``cls`` with the properties of the schema's ``sections`` added (before registering):
    section names (their single tables), or (section, table) pairs (one table alone)."""
    pairs = [s if isinstance(s, tuple) else (s, ...) for s in sections]
    cls.__annotations__.update(schema_properties(pairs, update))
    return cls


class FLAMETOMO_PG_camera(bpy.types.PropertyGroup):
    extra: StringProperty(name="Other settings", default="", options={"HIDDEN"},
                          description="Scene-file settings this version of the panel does not show (JSON), "
                                      "written back on export")
    # -- pose bookkeeping (exact scene-file round trips) ------------------------------
    look_at: FloatVectorProperty(name="Look at", size=3, default=(0.0, 0.0, 0.0),
                                 description="The point the camera was aimed at (mm); kept for scene files")
    up: FloatVectorProperty(name="Up", size=3, default=(0.0, 1.0, 0.0),
                            description="The up vector of the scene file; kept for scene files")
    order: IntProperty(name="Order", default=0, description="Position in the scene file")
    image: PointerProperty(name="Image", type=bpy.types.Image,
                           description="The image reconstruction uses for this camera "
                                       "(imported measurement or simulation)")


class FLAMETOMO_PG_volume(bpy.types.PropertyGroup):
    pass


_with_schema(FLAMETOMO_PG_camera, "camera", update=_sync_camera)
FLAMETOMO_PG_camera.__annotations__[schema.prop_name(schema.KIND)] = EnumProperty(
    name=schema.KIND.label, items=CAMERA_KIND_ITEMS, default=CAMERA_KIND_ITEMS[0][0], update=_sync_camera,
    description=schema.KIND.description)
_with_schema(FLAMETOMO_PG_volume, "volume", "phantom", update=_sync_volume)


def _sync_occluder(self, context):
    from . import sync
    sync.sync_occluder(self.id_data, context.scene)        # the plane object holding these properties


class FLAMETOMO_PG_occluder(bpy.types.PropertyGroup):
    """A [[camera.occluder]] table kept on a plane object; the plane's placement and size are the
    rest of it (``sync.occluder_dict``)."""
    camera: PointerProperty(name="Camera", type=bpy.types.Object,
                            description="The camera whose light path this occluder is in (a plane parented to a "
                                        "camera belongs to it)")


_with_schema(FLAMETOMO_PG_occluder, ("camera", schema.OCCLUDER.key), update=_sync_occluder)


class FLAMETOMO_PG_object(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLES, default="NONE")
    camera: PointerProperty(type=FLAMETOMO_PG_camera)
    volume: PointerProperty(type=FLAMETOMO_PG_volume)
    occluder: PointerProperty(type=FLAMETOMO_PG_occluder)
    fraction: FloatProperty(name="Fraction", default=0.0, description="Isosurface level (fraction of the maximum)")


class FLAMETOMO_PG_scene(bpy.types.PropertyGroup):
    backend: EnumProperty(name="Backend", items=(("opencl", "OpenCL", "OpenCL device (GPU or CPU), fast; where "
                                                  "none works, the cameras' assembled matrices on the host"),
                                                 ("numpy", "NumPy", "Float64 reference on the CPU; slow")),
                          description="Where the camera model runs")
    device: StringProperty(name="Device", default="",
                           description="OpenCL device: 'cpu', 'gpu', an index, a name fragment or 'host' "
                                       "(empty: the first device whose probe passes, GPUs first)")
    output_dir: StringProperty(name="Output folder", subtype="DIR_PATH", default="", options=PATH_OPTIONS,
                               description="Where images and reconstructions are written "
                                           "(empty: next to the .blend file, else a temporary folder)")
    scene_file: StringProperty(name="Scene file", subtype="FILE_PATH", options=PATH_OPTIONS,
                               description="The scene file last imported or exported")
    base_dir: StringProperty(name="Base folder", subtype="DIR_PATH", options=PATH_OPTIONS,
                             description="Folder relative file names of the scene refer to")
    extra: StringProperty(name="Other settings", default="", options={"HIDDEN"},
                          description="Scene-file settings this version of the panel does not show (JSON), "
                                      "written back on export")
    # -- simulation ------------------------------------------------------------------
    use_noise: BoolProperty(name="Noise", default=False, description="Add photon and read noise")
    photons_per_unit: FloatProperty(name="Photons per unit", default=1e6, min=1e-12,
                                    description="Photons per unit of image value (Poisson noise)")
    read_noise: FloatProperty(name="Read noise", default=0.0, min=0.0, description="Read noise (photons rms)")
    seed: IntProperty(name="Seed", default=0, min=0, description="Noise seed")
    iso_fractions: FloatVectorProperty(name="Isosurfaces", size=3, default=(0.02, 0.4, 0.7), min=0.0, max=1.0,
                                       precision=3, update=_sync_isosurfaces,
                                       description="Isosurface levels as fractions of the maximum "
                                                   "(blue, green, red; 0 hides one)")
    emission_strength: FloatProperty(name="Emission strength", default=1.0, min=0.0, soft_max=10.0,
                                     update=_sync_isosurfaces,
                                     description="Brightness of the rendered flame: the brightest ray through it "
                                                 "gains about this much (1: near white, not saturated); emission "
                                                 "below the lowest isosurface is not drawn")
    render_camera: EnumProperty(name="Render through", default="FRAME",
                                items=(("FRAME", "Flame View", "After Reconstruct, aim the 'Flame View' camera at "
                                                               "the flame and make it the scene camera (F12)"),
                                       ("KEEP", "Scene camera", "Leave the scene camera as it is")),
                                description="The camera F12 renders through after Reconstruct")
    design_points: IntProperty(name="Points", default=27, min=1, max=343,
                               description="Sample points of the predicted resolution: a k×k×k grid (a cube number)")
    design_blur_pixels: FloatProperty(name="Blur", default=2.0, min=0.01, soft_max=20.0,
                                      description="In focus: defocus blur under this many pixels")
    design_on: EnumProperty(name="On", items=(("ring", "Ring", "Azimuth about the vertical, elevation kept"),
                                              ("cap", "Sphere cap", "Azimuth and elevation")),
                            description="Where Optimize Placement moves the cameras")
    design_min_separation: FloatProperty(name="Min separation", default=10.0, min=0.0, max=179.0,
                                         description="Smallest angle between a moved camera's viewing direction "
                                                     "and any other's (°)")
    design_budget: IntProperty(name="Budget", default=40, min=1, description="Cheap evaluations of the search")
    design_confirm: IntProperty(name="Confirm", default=2, min=0,
                                description="Best candidates the full prediction confirms (besides the start)")
    setup_token: StringProperty(name="Set-up token", default="", options={"HIDDEN"},
                                description="New whenever the set-up is replaced (a sample loaded, a scene "
                                            "file imported): a job's result goes only into the set-up it was "
                                            "made from")
    design_summary: StringProperty(name="Design summary", default="", options={"HIDDEN"},
                                   description="The last Evaluate Set-up's summary (JSON)")
    live_preview: BoolProperty(name="Live Preview", default=False,
                               description="Preview the images again once a camera or the volume has been moved or "
                                           "changed (after the edit pauses); only changed cameras are imaged")


_with_schema(FLAMETOMO_PG_scene, "reconstruction", "sequence")


def attach():
    bpy.types.Object.flametomo = PointerProperty(type=FLAMETOMO_PG_object)
    bpy.types.Scene.flametomo = PointerProperty(type=FLAMETOMO_PG_scene)


def detach():
    for owner in (bpy.types.Object, bpy.types.Scene):
        if hasattr(owner, "flametomo"):
            del owner.flametomo
