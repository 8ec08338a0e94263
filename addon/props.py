"""Properties: the model's settings on cameras, the volume box and the scene.

Model lengths (focal lengths, radii, pitches, distances) are stored in
millimetres, as in scene files; where things sit in the 3-D scene (camera
poses, the volume's centre) comes from the objects themselves, in scene units
(``units.py`` converts).  Changing a setting re-syncs the Blender camera, the
microlens-array drawing or the volume box at once.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       IntVectorProperty, PointerProperty, StringProperty)

from ..backend.lightfield import ANGULAR_BASES
from ..backend.volume import PHANTOMS


def _sync_camera(self, context):
    from . import sync
    sync.sync_camera(self.id_data, context.scene)


def _sync_volume(self, context):
    from . import sync
    sync.sync_volume(self.id_data, context.scene)


def _sync_isosurfaces(self, context):
    from . import results
    results.update_isosurfaces(context.scene)


ROLES = (("NONE", "None", "Not part of the flame-tomography set-up"),
         ("CAMERA", "Camera", "A model camera"),
         ("MLA", "Microlens array", "The microlens array drawn behind a plenoptic camera's lens"),
         ("VOLUME", "Volume", "The voxel volume to reconstruct"),
         ("RESULT", "Result", "A reconstructed volume"),
         ("ISOSURFACE", "Isosurface", "An isosurface of a reconstructed volume"))

CAMERA_KINDS = (("SINGLE_LENS", "Single lens", "A main lens focusing onto the detector"),
                ("PLENOPTIC", "Plenoptic", "A main lens, a microlens array and the detector behind it"))


class FLAMETOMO_PG_camera(bpy.types.PropertyGroup):
    kind: EnumProperty(name="Kind", items=CAMERA_KINDS, default="SINGLE_LENS", update=_sync_camera,
                       description="Single-lens or plenoptic camera")
    focal_length: FloatProperty(name="Focal length", default=30.0, min=1e-3, precision=3, update=_sync_camera,
                                description="Main lens focal length (mm)")
    lens_radius: FloatProperty(name="Lens radius", default=5.0, min=1e-4, precision=3, update=_sync_camera,
                               description="Main lens aperture radius (mm)")
    detector_distance: FloatProperty(name="Detector distance", default=31.3, min=1e-3, precision=3,
                                     update=_sync_camera,
                                     description="Distance from the main lens to the detector (mm, single lens)")
    pixels: IntVectorProperty(name="Pixels", size=2, default=(128, 128), min=1, update=_sync_camera,
                              description="Detector pixels (columns, rows)")
    pitch: FloatProperty(name="Pixel pitch", default=0.02, min=1e-6, precision=5, step=0.1,
                         update=_sync_camera, description="Detector pixel pitch (mm)")
    angular_basis: EnumProperty(name="Angular basis",
                                items=[(b, b.capitalize(), f"{b} angular basis functions") for b in ANGULAR_BASES],
                                description="Angular discretization of the light field (paper §II)")
    angular_samples: IntVectorProperty(name="Angular samples", size=2, default=(8, 8), min=1,
                                       description="Angular samples across the main lens aperture (s, t)")
    array_pitch: FloatProperty(name="Array-plane pitch", default=0.0, min=0.0, precision=5,
                               description="Grid pitch on the microlens-array plane (mm); 0: the detector pitch")
    rotation_oversample: IntProperty(name="Rotation oversampling", default=1, min=1, max=8,
                                     description="Camera-frame voxels per world voxel edge (rotated cameras)")
    extra: StringProperty(name="Other settings", default="", options={"HIDDEN"},
                          description="Scene-file settings this version of the panel does not show (JSON), "
                                      "written back on export")
    # -- microlens array (plenoptic) --------------------------------------------------
    mla_distance_from_lens: FloatProperty(name="Distance from lens", default=112.0, min=1e-3, precision=3,
                                          update=_sync_camera,
                                          description="Main lens to microlens array (mm)")
    mla_distance_to_detector: FloatProperty(name="Distance to detector", default=2.2, min=1e-4, precision=4,
                                            update=_sync_camera,
                                            description="Microlens array to detector (mm)")
    mla_radius: FloatProperty(name="Lenslet radius", default=0.1, min=1e-5, precision=4, update=_sync_camera,
                              description="Radius of each lenslet (mm)")
    mla_focal_lengths: StringProperty(name="Lenslet focal lengths", default="2.8, 3.0, 3.2", update=_sync_camera,
                                      description="Comma-separated lenslet focal lengths (mm), assigned "
                                                  "cyclically over the lattice (multi-focus arrays)")
    mla_pattern: EnumProperty(name="Layout", items=(("hex", "Hexagonal", "Hexagonal lattice"),
                                                    ("rect", "Rectangular", "Rectangular lattice")),
                              update=_sync_camera, description="Lenslet lattice")
    mla_pitch: FloatProperty(name="Lenslet pitch", default=0.0, min=0.0, precision=4, update=_sync_camera,
                             description="Lattice pitch (mm); 0: twice the lenslet radius (touching lenslets)")
    # -- pose bookkeeping (exact scene-file round trips) ------------------------------
    look_at: FloatVectorProperty(name="Look at", size=3, default=(0.0, 0.0, 0.0),
                                 description="The point the camera was aimed at (mm); kept for scene files")
    up: FloatVectorProperty(name="Up", size=3, default=(0.0, 1.0, 0.0),
                            description="The up vector of the scene file; kept for scene files")
    order: IntProperty(name="Order", default=0, description="Position in the scene file")
    # -- measurement ----------------------------------------------------------------
    image: PointerProperty(name="Image", type=bpy.types.Image,
                           description="The image reconstruction uses for this camera "
                                       "(imported measurement or simulation)")
    measurement_image: StringProperty(name="Measured image", subtype="FILE_PATH",
                                      description="Image file of this camera's measurement (scene file)")
    measurement_weights: StringProperty(name="Weights", subtype="FILE_PATH",
                                        description="Per-pixel weight image (scene file; empty: uniform)")
    measurement_bayer: EnumProperty(name="Bayer channel",
                                    items=(("NONE", "None", "Monochrome sensor"), ("red", "Red", ""),
                                           ("green", "Green", ""), ("blue", "Blue", "")),
                                    description="Colour channel of a Bayer sensor to use")


class FLAMETOMO_PG_volume(bpy.types.PropertyGroup):
    shape: IntVectorProperty(name="Shape", size=3, default=(32, 32, 32), min=1, update=_sync_volume,
                             description="Voxels along world x, y, z")
    voxel_size: FloatVectorProperty(name="Voxel size", size=3, default=(3.125, 3.125, 3.125), min=1e-6,
                                    precision=4, update=_sync_volume, description="Voxel size (mm)")
    phantom: EnumProperty(name="Phantom",
                          items=[(k, k.capitalize(), f"The analytic {k} phantom") for k in sorted(PHANTOMS)]
                          + [("FILE", "File", "A volume file (.npy or .vdb)")],
                          default="torch", description="What simulated images show")
    phantom_file: StringProperty(name="Volume file", subtype="FILE_PATH",
                                 description="Volume file (.npy or .vdb) to image")
    supersample: IntProperty(name="Supersample", default=2, min=1, max=8,
                             description="Simulate on a grid this many times finer than the volume")


class FLAMETOMO_PG_object(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLES, default="NONE")
    camera: PointerProperty(type=FLAMETOMO_PG_camera)
    volume: PointerProperty(type=FLAMETOMO_PG_volume)
    fraction: FloatProperty(name="Fraction", default=0.0, description="Isosurface level (fraction of the maximum)")


class FLAMETOMO_PG_scene(bpy.types.PropertyGroup):
    backend: EnumProperty(name="Backend", items=(("opencl", "OpenCL", "OpenCL device (GPU or CPU); fast"),
                                                 ("numpy", "NumPy", "Float64 reference on the CPU; slow")),
                          description="Where the camera model runs")
    device: StringProperty(name="Device", default="",
                           description="OpenCL device: 'cpu', 'gpu', an index or a name fragment "
                                       "(empty: a GPU if present, else the CPU)")
    output_dir: StringProperty(name="Output folder", subtype="DIR_PATH", default="",
                               description="Where images and reconstructions are written "
                                           "(empty: next to the .blend file, else a temporary folder)")
    scene_file: StringProperty(name="Scene file", subtype="FILE_PATH",
                               description="The scene file last imported or exported")
    base_dir: StringProperty(name="Base folder", subtype="DIR_PATH",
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
    # -- reconstruction --------------------------------------------------------------
    iterations: IntProperty(name="Iterations", default=100, min=1, description="Iterations of the solver")
    beta: FloatProperty(name="Beta", default=1e-3, min=0.0, precision=6,
                        description="Weight of the smoothness regularizer")
    l1: FloatProperty(name="L1", default=0.0, min=0.0, precision=6, description="Weight of the sparsity term")
    potential: EnumProperty(name="Potential", items=(("quadratic", "Quadratic", ""), ("huber", "Huber", ""),
                                                     ("fair", "Fair", "")),
                            description="Regularizer potential on neighbour differences")
    delta: FloatProperty(name="Delta", default=0.01, min=1e-12, precision=5,
                         description="Edge-preserving potential's scale")
    subsets: IntProperty(name="Subsets", default=1, min=1, description="Ordered subsets (cameras/pixels)")
    estimate_gains: BoolProperty(name="Estimate gains", default=True,
                                 description="Estimate one gain per camera with the volume")
    iso_fractions: FloatVectorProperty(name="Isosurfaces", size=3, default=(0.02, 0.4, 0.7), min=0.0, max=1.0,
                                       precision=3, update=_sync_isosurfaces,
                                       description="Isosurface levels as fractions of the maximum "
                                                   "(blue, green, red; 0 hides one)")
    emission_strength: FloatProperty(name="Emission strength", default=5.0, min=0.0,
                                     update=_sync_isosurfaces,
                                     description="Brightness of the rendered flame (a ray across the box "
                                                 "through the maximum gains about this much)")


CLASSES = (FLAMETOMO_PG_camera, FLAMETOMO_PG_volume, FLAMETOMO_PG_object, FLAMETOMO_PG_scene)


def attach():
    bpy.types.Object.flametomo = PointerProperty(type=FLAMETOMO_PG_object)
    bpy.types.Scene.flametomo = PointerProperty(type=FLAMETOMO_PG_scene)


def detach():
    for owner in (bpy.types.Object, bpy.types.Scene):
        if hasattr(owner, "flametomo"):
            del owner.flametomo
