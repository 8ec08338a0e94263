"""The scene-file schema: one table of every field (docs/scene-files.md).

``FIELDS`` lists each key of a scene file once: where it sits (section,
sub-table, key), its type, unit, default (or ``REQUIRED``), bounds and help
text, and for camera fields which camera kinds it applies to.  Everything else
is derived from it: parsing and validation (``parse_scene``), writing
(``scene_dict``), the defaults of the settings dataclasses below, the
validation of settings built in code (``validate_reconstruction``), and in the
add-on the Blender properties, the panels and the import/export.  Adding a key
is one line in ``FIELDS`` (plus the attribute of the object that uses it).
The record classes of the table (``Field``, ``Table``), its type tags, the
vocabularies of its choices and its per-value checks are in ``key_types.py``; the typed reads
of one TOML table in ``table_reader.py``.

Which camera kinds a camera field applies to is not written in the table: a
field applies to a kind when the kind's class (``CAMERA_KINDS``) has the
attribute the field sets (``detector_distance`` on ``SingleLensCamera``,
``microlens_array`` on ``PlenopticCamera``), so a new kind gets its fields from
its own dataclass.  ``preset`` is the value a new Blender camera (or volume)
gets for a required field, per kind where the kinds differ: a camera made in
Blender and the same camera written as a minimal scene file are the same model.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.cameras import (
    CAMERA_KINDS,
    Camera,
    CodedMaskCamera,
    MicrolensArray,
    ModelSettings,
    PlenopticCamera,
    SingleLensCamera,
)
from ..model.errors import SceneError  # the model's checks raise it too
from ..model.lightfield import ANGULAR_BASES
from ..model.occluders import OCCLUDER_SHAPES, SHAPE_FIELDS, CodedMask, Occluder
from ..model.rotation import look_at_rotation
from ..model.volume import PHANTOMS, VolumeGrid
from .key_types import (
    BAYER_CHANNELS,
    BAYER_PATTERNS,
    BOOLEAN,
    CHOICE,
    DEG,
    IMAGE_CHANNELS,
    INTEGER,
    MM,
    NUMBER,
    NUMBERS,
    ORIENTATIONS,
    PATH,
    POTENTIALS,
    STRING,
    VECTOR,
    Field,
    Table,
    name_check,
    pattern_check,
    support_check,
)
from .table_reader import MAX_INTEGER, MAX_NUMBER, MIN_POSITIVE, MISSING, TableReader  # noqa: F401

SL, PL, CM = SingleLensCamera, PlenopticCamera, CodedMaskCamera
_MS, _MLA, _OC, _CM = ModelSettings, MicrolensArray, Occluder, CodedMask
_F = Field

FIELDS: tuple[Field, ...] = (
    # -- [volume] ----------------------------------------------------------------------------
    _F("volume", None, "shape", VECTOR, "Voxels along world x, y, z", size=3, integers=True, positive=True,
       preset=(32, 32, 32)),
    _F("volume", None, "voxel_size", VECTOR, "Voxel size", unit=MM, size=3, positive=True,
       preset=(3.125, 3.125, 3.125), digits=4),
    _F("volume", None, "center", VECTOR, "Centre of the volume", unit=MM, size=3, default=VolumeGrid.center,
       in_blender=False),
    # -- [phantom] ---------------------------------------------------------------------------
    _F("phantom", None, "kind", CHOICE, "What simulated images show", default="torch",
       choices=tuple(sorted(PHANTOMS)), excluded_by="file", label="Phantom", prop="phantom"),
    _F("phantom", None, "file", PATH, "Volume file (.npy or .vdb) to image instead of an analytic phantom",
       default=None, label="Volume file", prop="phantom_file"),
    _F("phantom", None, "supersample", INTEGER, "Simulate on a grid this many times finer than the volume",
       default=2, minimum=1, soft_max=8),
    # -- [[camera]] --------------------------------------------------------------------------
    _F("camera", None, "name", STRING, "Name of the camera (images are named after it)", check=name_check,
       preset={SL: "camera", PL: "plenoptic"}, in_blender=False),
    _F("camera", None, "kind", CHOICE, "Camera kind", choices=tuple(CAMERA_KINDS), in_blender=False),
    _F("camera", None, "position", VECTOR, "Centre of the main lens", unit=MM, size=3, in_blender=False,
       preset=(0.0, 0.0, -1000.0)),             # placeholders: Blender aims new cameras at the volume
    _F("camera", None, "look_at", VECTOR, "The point the camera is aimed at", unit=MM, size=3, in_blender=False,
       preset=(0.0, 0.0, 0.0)),
    _F("camera", None, "up", VECTOR, "Up direction of the image", size=3, default=(0.0, 1.0, 0.0),
       in_blender=False),
    _F("camera", "lens", "focal_length", NUMBER, "Main lens focal length", unit=MM, positive=True,
       preset={SL: 30.0, PL: 105.0}),
    _F("camera", "lens", "radius", NUMBER, "Main lens aperture radius", unit=MM, positive=True,
       attr="lens_radius", label="Lens radius", preset={SL: 5.0, PL: 4.5}),
    _F("camera", "detector", "pixels", VECTOR, "Detector pixels (columns, rows)", size=2, integers=True,
       positive=True, preset={SL: (128, 128), PL: (256, 256)}),
    _F("camera", "detector", "pitch", NUMBER, "Detector pixel pitch", unit=MM, positive=True,
       label="Pixel pitch", preset=0.02, digits=5),
    _F("camera", "detector", "distance", NUMBER, "Distance from the main lens to the detector", unit=MM,
       positive=True, attr="detector_distance", label="Detector distance", preset=31.3, image_plane=True),
    _F("camera", "detector", "offset", VECTOR, "Shift of the detector in its own plane (s, t) from the optical axis: "
       "the principal-point offset (column (cols-1)/2 + s/pitch, row (rows-1)/2 - t/pitch); plenoptic: where the "
       "main lens's axis meets the sensor, the microlens array moving with the sensor", unit=MM, size=2,
       default=SL.detector_offset, attr="detector_offset", label="Detector offset", digits=5, omit_default=True),
    _F("camera", "microlens_array", "distance_from_lens", NUMBER, "Main lens to microlens array", unit=MM,
       positive=True, preset=112.0, image_plane=True),
    _F("camera", "microlens_array", "distance_to_detector", NUMBER, "Microlens array to detector", unit=MM,
       positive=True, preset=2.2, digits=4),
    _F("camera", "microlens_array", "radius", NUMBER, "Radius of each lenslet", unit=MM, positive=True,
       label="Lenslet radius", preset=0.1, digits=4),
    _F("camera", "microlens_array", "focal_lengths", NUMBERS, "Lenslet focal lengths, assigned cyclically "
       "over the lattice (multi-focus arrays); comma-separated in Blender", unit=MM, positive=True,
       label="Focal lengths", preset=(2.8, 3.0, 3.2)),
    _F("camera", "microlens_array", "pattern", CHOICE, "Lenslet lattice", default=_MLA.pattern,
       choices=("hex", "rect"), choice_labels=("Hexagonal", "Rectangular"), label="Layout"),
    _F("camera", "microlens_array", "pitch", NUMBER, "Lattice pitch", unit=MM, positive=True,
       default=_MLA.pitch, none_means="twice the lenslet radius (touching lenslets)", label="Lenslet pitch",
       digits=4),
    _F("camera", "microlens_array", "rotation", NUMBER, "In-plane rotation of the lenslet lattice, "
       "counter-clockwise from +s toward +t", unit=DEG, default=_MLA.rotation, label="Array rotation", digits=4,
       omit_default=True),
    _F("camera", "microlens_array", "offset", VECTOR, "Centre of lenslet (0, 0) in the detector frame (s, t), "
       "from the detector's centre", unit=MM, size=2, default=_MLA.offset, label="Array offset", digits=5,
       omit_default=True),
    # -- [[camera.occluder]] (backend/model/occluders.py).  In Blender an occluder is a plane object
    # in front of its camera: its placement and dimensions give distance, center, rotation and the
    # opening's size (a disc's diameter, a slit's width: the plane's width); the rest are properties
    _F("camera", "occluder", "distance", NUMBER, "Distance of the occluder's plane from the main lens along the "
       "optical axis: positive in front of the lens (scene side), negative inside the camera", unit=MM,
       in_blender=False),
    _F("camera", "occluder", "shape", CHOICE, "The opening: rectangle (size), disc (radius), slit (width, "
       "unbounded along t), holes (radius, pitch; within size if given) or image (file, size)",
       default=_OC.shape, choices=OCCLUDER_SHAPES, omit_default=True),
    _F("camera", "occluder", "size", VECTOR, "Width (along s) and height (along t) of a rectangle, of an image, "
       "or of the holed area", unit=MM, size=2, positive=True, default=None, in_blender=False),
    _F("camera", "occluder", "radius", NUMBER, "Radius of a disc or of each hole", unit=MM, positive=True,
       default=None, none_means="not given", shown_if=("shape", ("holes",)), label="Hole radius"),
    _F("camera", "occluder", "width", NUMBER, "Width of a slit", unit=MM, positive=True, default=None,
       in_blender=False),
    _F("camera", "occluder", "pitch", NUMBER, "Spacing of the holes (a square lattice)", unit=MM, positive=True,
       default=None, none_means="not given", shown_if=("shape", ("holes",)), label="Hole pitch",
       prop="occluder_hole_pitch"),
    _F("camera", "occluder", "file", PATH, "Transmission image (grey, 0..1; integer files: 0..their largest "
       "code), row 0 at the top, as seen from behind the camera", default=None, shown_if=("shape", ("image",)),
       label="Transmission image"),
    _F("camera", "occluder", "center", VECTOR, "Centre of the shape on its plane (s right, t up, from the "
       "optical axis)", unit=MM, size=2, default=_OC.center, in_blender=False, omit_default=True),
    _F("camera", "occluder", "rotation", NUMBER, "In-plane turn of the shape, counter-clockwise from +s toward "
       "+t", unit=DEG, default=_OC.rotation, in_blender=False, omit_default=True),
    _F("camera", "occluder", "invert", BOOLEAN, "The shape blocks and the rest passes (a bluff body, a rod)",
       default=_OC.invert, omit_default=True),
    # -- [camera.coded_mask] ---------------------------------------------------------------------
    _F("camera", "coded_mask", "distance_to_detector", NUMBER, "Mask to detector", unit=MM, positive=True,
       preset={CM: 1.0}),
    _F("camera", "coded_mask", "file", PATH, "Mask image (grey, 0..1; integer files: 0..their largest code), "
       "row 0 at the top, as seen from behind the camera; without one, a random binary pattern",
       default=_CM.file, label="Mask image"),
    _F("camera", "coded_mask", "cells", VECTOR, "Cells (cols, rows) of the random pattern", size=2,
       integers=True, positive=True, default=_CM.cells),
    _F("camera", "coded_mask", "seed", INTEGER, "Seed of the random pattern (numpy.random.default_rng)",
       default=_CM.seed, minimum=0),
    _F("camera", "coded_mask", "open_fraction", NUMBER, "Chance of each cell of the random pattern to be open",
       positive=True, default=_CM.open_fraction),
    _F("camera", "model", "angular_basis", CHOICE, "Angular discretization of the light field (paper §II)",
       default=_MS.angular_basis, choices=ANGULAR_BASES),
    _F("camera", "model", "angular_samples", VECTOR, "Angular samples across the main lens aperture (s, t)",
       default=_MS.angular_samples, size=2, integers=True, positive=True),
    _F("camera", "model", "array_pitch", NUMBER, "Grid pitch on the microlens-array plane", unit=MM,
       positive=True, default=_MS.array_pitch, none_means="the detector pitch", label="Array-plane pitch",
       digits=5),
    _F("camera", "model", "occluder_pitch", NUMBER, "Grid pitch on the plane of the camera's occluders", unit=MM,
       positive=True, default=_MS.occluder_pitch, none_means="half a detector pixel seen on that plane, or a "
       "quarter of an angular cell's blur there where that is wider", label="Occluder-plane pitch", digits=5,
       omit_default=True),
    _F("camera", "model", "rotation_oversample", INTEGER, "Camera-frame voxels per world voxel edge "
       "(rotated cameras)", default=_MS.rotation_oversample, minimum=1, label="Rotation oversampling",
       soft_max=8),
    _F("camera", "measurement", "image", PATH, "Image file of this camera's measurement", default=None,
       label="Measured image"),
    _F("camera", "measurement", "weights", PATH, "Per-pixel weight image (empty: uniform)", default=None),
    _F("camera", "measurement", "bayer", CHOICE, "Colour channel of a Bayer sensor to use (none: monochrome)",
       default=None, choices=BAYER_CHANNELS, label="Bayer channel"),
    _F("camera", "measurement", "bayer_pattern", CHOICE, "The Bayer mosaic's colours at the file's first two "
       "rows and columns (row 0: the first two letters)", default="RGGB", choices=BAYER_PATTERNS,
       label="Bayer pattern", omit_default=True, shown_if=("bayer", BAYER_CHANNELS)),
    _F("camera", "measurement", "bit_depth", INTEGER, "Significant bits of an integer image file's values, held in "
       "its top bits (a 12-bit sensor in a 16-bit TIFF written << 4: 12); values are then divided by "
       "2^(file bits - bit_depth) into sensor counts (0: the values as stored)", default=0, minimum=0,
       label="Bit depth", soft_max=16, omit_default=True,
       check=lambda v: None if v <= 32 else "at most 32 (the bits of an integer image file: 8, 16 or 32)"),
    _F("camera", "measurement", "dark", PATH, "Dark frame (same exposure, lens capped) subtracted from the image "
       "and the white image; its hot pixels get weight 0", default=None, label="Dark frame"),
    _F("camera", "measurement", "dark_level", NUMBER, "Constant dark level subtracted instead of a dark frame, in "
       "sensor counts", default=None, nonnegative=True, none_means="no dark level", label="Dark level",
       digits=2),
    _F("camera", "measurement", "white", PATH, "White (flat-field) image: the image is divided by it over the model's "
       "own white image (pixel gains, not the vignetting the model predicts); its dead pixels get weight 0",
       default=None, label="White image"),
    _F("camera", "measurement", "saturation", NUMBER, "Pixels at or above this raw value (sensor counts, before the "
       "dark is subtracted) get weight 0", default=None, positive=True, none_means="no saturation limit",
       digits=1),
    _F("camera", "measurement", "channel", CHOICE, "Channel of a colour (RGB/RGBA) image or weight file to use, "
       "never alpha (none: one colour channel; with bayer: that colour)", default=None, choices=IMAGE_CHANNELS,
       choice_labels=("Red (R)", "Green (G)", "Blue (B)"), label="Image channel"),
    _F("camera", "measurement", "orientation", CHOICE, "How the image file is turned against the upright "
       "picture seen through the camera (a camera mounted on its side or read out mirrored)",
       default="upright", choices=ORIENTATIONS,
       choice_labels=("Upright", "Rotated 180°", "Rows flipped", "Columns flipped", "Transposed")),
    _F("camera", "measurement", "read_noise", NUMBER, "Standard deviation of the read noise, in image units",
       default=None, nonnegative=True, none_means="estimated from the image", digits=6),
    _F("camera", "measurement", "photons_per_unit", NUMBER, "Photo-electrons per image unit (shot noise: "
       "variance = signal / photons_per_unit)", default=None, positive=True,
       none_means="estimated from the image", label="Photons per unit", digits=4),
    _F("camera", "measurement", "frame_offset", INTEGER, "Added to a frame's number to find this camera's file "
       "or page of a [sequence] (a camera whose numbering is shifted)", default=0, label="Frame offset",
       omit_default=True),
    # -- [reconstruction] --------------------------------------------------------------------
    _F("reconstruction", None, "iterations", INTEGER, "Iterations of the solver", default=100, minimum=1),
    _F("reconstruction", None, "beta", NUMBER, "Weight of the smoothness prior on the flame: neighbour voxels "
       "differ by about level/sqrt(beta), level the flame's bright level read from the images (the same for one "
       "camera or ten)", default=1.0, nonnegative=True, digits=6),
    _F("reconstruction", None, "l1", NUMBER, "Weight of the sparsity term", default=0.0, nonnegative=True,
       label="L1", digits=6),
    _F("reconstruction", None, "potential", CHOICE, "Regularizer potential on neighbour differences",
       default="quadratic", choices=POTENTIALS),
    _F("reconstruction", None, "delta", NUMBER, "Edge-preserving potential's scale, relative to the volume's level "
       "(a high percentile of the first solver step, in the images' units): neighbour differences above delta "
       "times it are edges", default=0.05, positive=True, digits=5, shown_if=("potential", ("huber", "fair"))),
    _F("reconstruction", None, "subsets", INTEGER, "Ordered subsets: the main-lens aperture's angular cells "
       "are split into this many groups, one update per group (1: all cells at once)", default=1, minimum=1),
    _F("reconstruction", None, "estimate_gains", BOOLEAN, "Estimate one gain per camera with the volume "
       "(each camera records its gain times the model's image; the reference camera's gain is 1)",
       default=True),
    _F("reconstruction", None, "reference_camera", STRING, "Camera whose gain is 1: it sets the volume's units",
       default=None, check=lambda v: None if v is None else name_check(v), none_means="the first camera"),
    _F("reconstruction", None, "support", STRING, "Voxels the solver may make non-zero: auto (those some "
       "lit pixel sees in every camera that sees them), none (all), or a volume file (.npy/.vdb, > 0: free)",
       default="auto", check=support_check),
    # -- [sequence] (image sequences: reconstruct-sequence, backend/sequence/run.py) -----------------
    _F("sequence", None, "pattern", STRING, "Each camera's frame files, relative to the scene: a pattern with "
       "{camera} and {frame} (e.g. images/{camera}/{frame:04d}.tif); without {frame}, one multi-page TIFF per "
       "camera whose page (from 0) is the frame's number", check=pattern_check),
    _F("sequence", None, "first", INTEGER, "First frame number", default=0, minimum=0),
    _F("sequence", None, "last", INTEGER, "Last frame number (included)", minimum=0, preset=0),
    _F("sequence", None, "step", INTEGER, "Frame number step", default=1, minimum=1),
    _F("sequence", None, "gain_frames", INTEGER, "Frames at the start of the sequence whose camera gains are "
       "estimated (geometric mean) and held for every frame", default=1, minimum=1),
    # -- [[window]] (optical access of a combustion chamber: backend/design/resolution.py) -----------------
    # not on Blender objects (in_blender=False): the add-on keeps a scene's windows as they are
    _F("window", None, "name", STRING, "Name of the window", check=name_check, in_blender=False),
    _F("window", None, "center", VECTOR, "Centre of the window's rectangle in the chamber wall", unit=MM, size=3,
       in_blender=False),
    _F("window", None, "normal", VECTOR, "Normal of the window's plane (either side)", size=3, in_blender=False),
    _F("window", None, "up", VECTOR, "Direction of the rectangle's height (made normal to the window)", size=3,
       default=(0.0, 1.0, 0.0), in_blender=False),
    _F("window", None, "size", VECTOR, "Width and height of the rectangle", unit=MM, size=2, positive=True,
       in_blender=False),
)


def fields(section: str, table: Any = ...) -> list[Field]:
    """The fields of ``section`` (only those of sub-table ``table`` when given; None:
    the section's own keys)."""
    return [f for f in FIELDS if f.section == section and (table is ... or f.table == table)]


def field_at(section: str, table: str | None, key: str) -> Field:
    for f in FIELDS:
        if (f.section, f.table, f.key) == (section, table, key):
            return f
    raise KeyError(f"{section}.{table}.{key}")


def _default(section: str, key: str):
    return field_at(section, None, key).default


# -- settings built from the table ---------------------------------------------------------
# Their defaults are the table's (written once); the camera, volume and microlens-array
# classes keep theirs in their own modules and the table reads them from there.

@dataclass
class PhantomSpec:
    kind: str | None = _default("phantom", "kind")
    file: str | None = _default("phantom", "file")
    supersample: int = _default("phantom", "supersample")


@dataclass
class ReconstructionSettings:
    iterations: int = _default("reconstruction", "iterations")
    beta: float = _default("reconstruction", "beta")
    l1: float = _default("reconstruction", "l1")
    potential: str = _default("reconstruction", "potential")
    delta: float = _default("reconstruction", "delta")
    subsets: int = _default("reconstruction", "subsets")
    estimate_gains: bool = _default("reconstruction", "estimate_gains")
    reference_camera: str | None = _default("reconstruction", "reference_camera")
    support: str = _default("reconstruction", "support")


@dataclass
class Measurement:
    image: str | None = field_at("camera", "measurement", "image").default
    weights: str | None = field_at("camera", "measurement", "weights").default
    bayer: str | None = field_at("camera", "measurement", "bayer").default
    channel: str | None = field_at("camera", "measurement", "channel").default
    orientation: str = field_at("camera", "measurement", "orientation").default
    read_noise: float | None = field_at("camera", "measurement", "read_noise").default
    photons_per_unit: float | None = field_at("camera", "measurement", "photons_per_unit").default
    bayer_pattern: str = field_at("camera", "measurement", "bayer_pattern").default
    bit_depth: int = field_at("camera", "measurement", "bit_depth").default
    dark: str | None = field_at("camera", "measurement", "dark").default
    dark_level: float | None = field_at("camera", "measurement", "dark_level").default
    white: str | None = field_at("camera", "measurement", "white").default
    saturation: float | None = field_at("camera", "measurement", "saturation").default
    frame_offset: int = field_at("camera", "measurement", "frame_offset").default


@dataclass(frozen=True)
class Window:
    """``[[window]]``: a rectangle in the chamber wall that cameras look through (docs/design.md).
    With windows in a scene, a line of sight that crosses none is blocked by the walls
    (``design.line_of_sight_open``)."""
    name: str
    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    size: tuple[float, float]
    up: tuple[float, float, float] = field_at("window", None, "up").default

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (normal, width direction, height direction) of the rectangle."""
        n = np.asarray(self.normal, float)
        n = n / np.linalg.norm(n)
        up = np.asarray(self.up, float)
        v = up - np.dot(up, n) * n
        v /= np.linalg.norm(v)
        return n, np.cross(v, n), v


@dataclass
class SequenceSpec:
    """``[sequence]``: the frames of an image sequence (backend/sequence/run.py)."""
    pattern: str
    last: int
    first: int = _default("sequence", "first")
    step: int = _default("sequence", "step")
    gain_frames: int = _default("sequence", "gain_frames")


TABLES: tuple[Table, ...] = (
    Table("volume", None, build=VolumeGrid, geometry=True),
    Table("phantom", None, required=False, build=PhantomSpec),
    Table("camera", None, array=True),
    Table("camera", "lens", geometry=True),
    Table("camera", "detector", geometry=True),
    Table("camera", "microlens_array", build=MicrolensArray, attr="microlens_array", prefix="mla_",
          label="Microlens array", geometry=True),
    Table("camera", "coded_mask", build=CodedMask, attr="coded_mask", prefix="mask_", label="Coded mask",
          geometry=True),
    Table("camera", "occluder", required=False, build=Occluder, attr="occluders", prefix="occluder_", label="Occluder",
          geometry=True, array=True),
    Table("camera", "model", required=False, build=ModelSettings, attr="model"),
    Table("camera", "measurement", required=False, build=Measurement, prefix="measurement_",
          label="Measurement"),
    Table("reconstruction", None, required=False, build=ReconstructionSettings),
    Table("sequence", None, required=False, build=SequenceSpec, prefix="sequence_", label="Sequence"),
    Table("window", None, required=False, build=Window, array=True),
)


def table(section: str, key: str | None = None) -> Table:
    return next(t for t in TABLES if (t.section, t.key) == (section, key))


MICROLENS_ARRAY = table("camera", "microlens_array")     # the cameras that have one are plenoptic


def sub_tables(section: str) -> list[Table]:
    """The sub-tables of ``section`` that hold one table each (``[camera.lens]``)."""
    return [t for t in TABLES if t.section == section and t.key is not None and not t.array]


OCCLUDER = table("camera", "occluder")      # [[camera.occluder]]: a list of tables in a camera


def prop_name(f: Field) -> str:
    """The Blender property holding ``f`` (stored in .blend files: keep it stable)."""
    return f.prop or table(f.section, f.table).prefix + f.attr


KIND = field_at("camera", None, "kind")          # its value picks the camera class (CAMERA_KINDS)


# -- camera kinds --------------------------------------------------------------------------

def _attributes(kind: type) -> set[str]:
    return {a.name for a in dataclasses.fields(kind)}


def applies(item: Field | Table, kind: type[Camera]) -> bool:
    """Whether a camera field or sub-table belongs to cameras of class ``kind``: the class
    has the attribute it sets."""
    if isinstance(item, Field):
        t = table(item.section, item.table)
        if t.key is not None and t.attr is None and t.build is not None:
            return True                               # its own object (the measurement)
        if t.attr is not None:
            return t.attr in _attributes(kind)
        return item.attr in _attributes(kind) or hasattr(kind, item.attr)     # kind: a class attribute
    if item.attr is None:
        return True
    return item.attr in _attributes(kind)


def camera_fields(kind: type[Camera]) -> list[Field]:
    """The fields of a camera of class ``kind`` in its own and its single sub-tables, in file order."""
    return [f for f in fields("camera") if f.table != OCCLUDER.key and applies(f, kind)]


def image_plane_field(kind: type[Camera]) -> Field:
    """The distance from the main lens to the plane it images onto, for ``kind`` (the
    detector, or the microlens array): what focusing is computed from."""
    return next(f for f in camera_fields(kind) if f.image_plane)


def kind_of(name: str) -> type[Camera]:
    return CAMERA_KINDS[name]


def _kinds_with(item) -> str:
    return " or ".join(f'"{k}"' for k, cls in CAMERA_KINDS.items() if applies(item, cls))


# -- reading -------------------------------------------------------------------------------

#: every key the schema knows, at any level: a given key outside it is a typo
_SCHEMA_KEYS = frozenset({f.key for f in FIELDS} | {t.key for t in TABLES if t.key} | {t.section for t in TABLES})


class _Section(TableReader):
    """Reads of the scene file's tables: a misspelt required key is named from every key the schema knows."""
    known = _SCHEMA_KEYS


def _read(sec: _Section, f: Field):
    """The value of ``f`` in ``sec``, checked against the table (its default when absent)."""
    default = MISSING if f.required else f.default
    if f.type == NUMBER:
        v = sec.number(f.key, default, positive=f.positive, nonnegative=f.nonnegative)
    elif f.type == INTEGER:
        v = sec.integer(f.key, default, minimum=f.minimum)
    elif f.type == VECTOR:
        v = sec.vector(f.key, f.size, default, kind=int if f.integers else float, positive=f.positive)
    elif f.type == NUMBERS:
        v = sec.numbers(f.key, default, positive=f.positive)
    elif f.type == CHOICE:
        v = sec.choice(f.key, f.choices + ((None,) if f.default is None else ()), default)
    elif f.type in (STRING, PATH):
        v = sec.string(f.key, default)
    elif f.type == BOOLEAN:
        v = sec.boolean(f.key, default)
    else:
        raise TypeError(f"{f.path}: unknown field type {f.type!r}")
    expected = f.check(v) if f.check is not None else None
    if expected:
        sec._fail(f.key, v, expected)
    return v


# Checks across the fields of one table: (section, sub-table) -> check(section reader, values).

def _check_pose(sec: _Section, v: dict):
    fwd = np.subtract(v["look_at"], v["position"])
    up = v["up"]
    if not np.all(np.isfinite(fwd)) or not np.linalg.norm(fwd) >= 1e-12:     # the model's tolerance
        sec._fail("look_at", list(v["look_at"]), "a point different from position")
    try:                                    # the pose the model will use: the same test, no other
        look_at_rotation(v["position"], v["look_at"], up)
    except ValueError:
        sec._fail("up", list(up), "a direction not parallel to look_at - position")


def _check_lenslet_pitch(sec: _Section, v: dict):
    if v["pitch"] is not None and v["pitch"] < 2 * v["radius"]:
        sec._fail("pitch", v["pitch"], f"a pitch >= 2 * radius = {2 * v['radius']} (lenslets would overlap)")


def _check_dark(sec: _Section, v: dict):
    if v["dark"] and v["dark_level"] is not None:
        sec._fail("dark_level", v["dark_level"], "no dark_level beside dark (a dark frame or a constant, not both)")


def _check_occluder(sec: _Section, v: dict):
    need = [k for k in SHAPE_FIELDS[v["shape"]] if v[k] is None]
    if need:
        raise SceneError(f"{sec.path}: a {v['shape']} occluder needs {' and '.join(need)}")


def _check_fraction(sec: _Section, v: dict):
    if v["open_fraction"] > 1:
        sec._fail("open_fraction", v["open_fraction"], "a chance between 0 and 1")


def _check_window(sec: _Section, v: dict):
    n, up = np.asarray(v["normal"], float), np.asarray(v["up"], float)
    if not np.linalg.norm(n) > 1e-12:
        sec._fail("normal", list(v["normal"]), "a non-zero direction")
    if np.linalg.norm(np.cross(n / np.linalg.norm(n), up)) <= 1e-9 * max(float(np.linalg.norm(up)), 1e-300):
        sec._fail("up", list(v["up"]), "a direction not parallel to normal")


CHECKS: dict[tuple[str, str | None], Callable[[_Section, dict], None]] = {
    ("camera", None): _check_pose,
    ("window", None): _check_window,
    ("camera", "microlens_array"): _check_lenslet_pitch,
    ("camera", "measurement"): _check_dark,
    ("camera", "occluder"): _check_occluder,
    ("camera", "coded_mask"): _check_fraction,
}


def _read_table(sec: _Section, section: str, key: str | None, kind: type[Camera] | None = None,
                given: dict | None = None) -> dict:
    """``{attr: value}`` of the fields of one table (those of ``kind`` for cameras; ``given``:
    values already read); a field of another kind that is given is an error naming the
    kinds it belongs to."""
    values = dict(given or {})
    for f in fields(section, key):
        if kind is not None and not applies(f, kind):
            if f.key in sec.data:
                sec._fail(f.key, sec.data[f.key], f"no {f.key} for a {kind.kind} camera (use kind = {_kinds_with(f)})")
            continue
        if f.excluded_by is not None:
            other = field_at(section, key, f.excluded_by)
            if other.attr not in values:
                values[other.attr] = _read(sec, other)
            if values[other.attr]:
                if f.key in sec.data:
                    sec._fail(f.key, sec.data[f.key], f"no {f.key} beside {f.excluded_by} (one or the other)")
                values[f.attr] = None
                continue
        if f.attr in values:
            continue
        values[f.attr] = _read(sec, f)
    check = CHECKS.get((section, key))
    if check is not None:
        check(sec, {f.key: values[f.attr] for f in fields(section, key) if f.attr in values})
    return values


def _read_object(data, section: str):
    """The object of a single-table section (volume, phantom, reconstruction), or its
    defaults when an optional section is absent."""
    t = table(section)
    assert t.build is not None, f"table {section!r} builds no object"
    if data is None:
        return t.build()
    sec = _Section(data, section)
    obj = t.build(**_read_table(sec, section, None))
    sec.done()
    return obj


def parse_camera(data, index: int) -> tuple[Camera, Measurement]:
    """One [[camera]] table: the camera (of the class its kind names) and its measurement."""
    sec = _Section(data, f"camera[{index}]")
    name = _read(sec, field_at("camera", None, "name"))
    sec.path = f"camera[{name}]"
    kind = kind_of(_read(sec, field_at("camera", None, "kind")))
    values = _read_table(sec, "camera", None, kind, given={"name": name, "kind": kind.kind})
    del values["kind"]                               # the class, not an argument
    measurement = Measurement()
    for t in sub_tables("camera"):
        if not applies(t, kind):
            if t.key in data:
                sec._fail(t.key, data[t.key], f"no {t.key} for a {kind.kind} camera (use kind = {_kinds_with(t)})")
            continue
        sub = sec.table(t.key, MISSING if t.required else None)
        if sub is None:
            continue                                 # the camera's own defaults are the table's
        sub_values = _read_table(sub, "camera", t.key, kind)
        sub.done()
        if t.build is Measurement:
            measurement = Measurement(**sub_values)
        elif t.build is not None:
            values[t.attr] = t.build(**sub_values)
        else:
            values.update(sub_values)
    if OCCLUDER.key in data or applies(OCCLUDER, kind):
        values.update(_read_occluders(sec, data.get(OCCLUDER.key), kind))
    sec.done()
    return kind(**values), measurement


def _read_occluders(sec: _Section, raw, kind: type[Camera]) -> dict:
    """``{"occluders": (Occluder, ...)}`` of a camera's [[camera.occluder]] tables (none: {})."""
    key, attr = str(OCCLUDER.key), str(OCCLUDER.attr)
    sec.seen.add(key)
    if raw is None:
        return {}
    if not applies(OCCLUDER, kind):
        sec._fail(key, raw, f"no {key} for a {kind.kind} camera (use kind = {_kinds_with(OCCLUDER)})")
    if not isinstance(raw, list):
        sec._fail(key, raw, f"[[{sec.path.split('[')[0]}.{key}]] tables")
    out = []
    for i, item in enumerate(raw):
        sub = _Section(item, f"{sec.path}.{key}[{i}]")
        out.append(Occluder(**_read_table(sub, "camera", key)))
        sub.done()
    return {attr: tuple(out)}


def parse_scene(data) -> tuple:
    """(volume, phantom, cameras, measurements, reconstruction, sequence or None, windows) of a
    scene-file dict."""
    top = _Section(data, "scene")
    volume = _read_object(top._get("volume", MISSING), "volume")
    phantom = _read_object(top._get("phantom", None), "phantom")
    cams_raw = top._get("camera", MISSING)
    if not isinstance(cams_raw, list) or not cams_raw:
        top._fail("camera", cams_raw, "one or more [[camera]] tables")
    cameras, measurements = [], {}
    for i, c in enumerate(cams_raw):
        cam, m = parse_camera(c, i)
        if cam.name in measurements:
            raise SceneError(f"camera[{i}].name = {cam.name!r}: expected a unique name (used twice)")
        cameras.append(cam)
        measurements[cam.name] = m
    reconstruction = _read_object(top._get("reconstruction", None), "reconstruction")
    ref = reconstruction.reference_camera
    if ref is not None and ref not in measurements:
        raise SceneError(f"reconstruction.reference_camera = {ref!r}: no camera has that name; expected one of "
                         f"{list(measurements)} (or leave it out: the first camera)")
    raw = top._get("sequence", None)
    sequence = _read_object(raw, "sequence") if raw is not None else None
    windows = parse_windows(top._get("window", None))
    if sequence is not None and sequence.last < sequence.first:
        raise SceneError(f"sequence.last = {sequence.last}: expected a frame number >= sequence.first = "
                         f"{sequence.first}")
    top.done()
    return volume, phantom, cameras, measurements, reconstruction, sequence, windows


def parse_windows(raw) -> list[Window]:
    """The [[window]] tables (none: an empty list), names unique."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise SceneError(f"window = {raw!r}: expected [[window]] tables")
    out: list[Window] = []
    for i, w in enumerate(raw):
        sec = _Section(w, f"window[{i}]")
        name = _read(sec, field_at("window", None, "name"))
        sec.path = f"window[{name}]"
        if any(o.name == name for o in out):
            raise SceneError(f"window[{i}].name = {name!r}: expected a unique name (used twice)")
        out.append(Window(**_read_table(sec, "window", None, given={"name": name})))
        sec.done()
    return out


def validate_reconstruction(settings: ReconstructionSettings) -> ReconstructionSettings:
    """The scene file's checks for settings built in code (raises ``SceneError``)."""
    data = {f.key: getattr(settings, f.attr) for f in fields("reconstruction")}
    _read_table(_Section(data, "reconstruction"), "reconstruction", None)
    return settings


# -- writing -------------------------------------------------------------------------------

def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def _write(obj, section: str, key: str | None, kind=None) -> dict:
    out = {}
    for f in fields(section, key):
        if kind is not None and not applies(f, kind):
            continue
        v = getattr(obj, f.attr)
        if v is not None and v != "" and not (f.omit_default and v == f.default):
            out[f.key] = _plain(v)
    return out


def camera_dict(cam: Camera, measurement: Measurement | None = None) -> dict:
    kind = type(cam)
    d = _write(cam, "camera", None, kind)
    for t in sub_tables("camera"):
        if not applies(t, kind):
            continue
        if t.build is Measurement:
            sub = _write(measurement, "camera", t.key) if measurement is not None else {}
        else:
            sub = _write(getattr(cam, t.attr) if t.attr else cam, "camera", t.key, kind)
        if sub or t.required:
            d[t.key] = sub
    occluders = getattr(cam, str(OCCLUDER.attr), ())
    if occluders:
        d[str(OCCLUDER.key)] = [_write(o, "camera", OCCLUDER.key) for o in occluders]
    return d


def scene_dict(volume, phantom, cameras, measurements, reconstruction, sequence=None, windows=()) -> dict:
    """A plain dict in the scene-file schema; ``parse_scene`` reads it back unchanged."""
    out = {"volume": _write(volume, "volume", None), "phantom": _write(phantom, "phantom", None),
           "camera": [camera_dict(c, measurements.get(c.name)) for c in cameras],
           "reconstruction": _write(reconstruction, "reconstruction", None)}
    if sequence is not None:
        out["sequence"] = _write(sequence, "sequence", None)
    if windows:
        out["window"] = [_write(w, "window", None) for w in windows]
    return out


def known_keys(section: str) -> dict:
    """``{key: None or {sub-keys}}`` of one [[camera]] table (``section="camera"``) or of
    the whole file (``section=None``): what the schema reads, two levels deep."""
    if section is None:
        return {t.section: (None if t.array else {f.key for f in fields(t.section, None)})
                for t in TABLES if t.key is None}
    out: dict = {f.key: None for f in fields(section, None)}
    out.update({t.key: {f.key for f in fields(section, t.key)} for t in sub_tables(section)})
    out.update({t.key: None for t in TABLES if t.section == section and t.array and t.key})    # [[camera.occluder]]
    return out


def example_camera(kind: type[Camera], **given) -> dict:
    """A minimal [[camera]] table of ``kind``: its required keys at their presets, and the
    keys ``given`` (by key, e.g. ``position=...``)."""
    d: dict = {}
    for f in camera_fields(kind):
        if not f.required and f.key not in given:
            continue
        v = given[f.key] if f.key in given else (kind.kind if f.attr == "kind" else f.preset_for(kind))
        (d.setdefault(f.table, {}) if f.table else d)[f.key] = _plain(v)
    return d


def preset_camera(kind: type[Camera]) -> Camera:
    """The camera of class ``kind`` that a minimal scene file at the presets describes."""
    return parse_camera(example_camera(kind), 0)[0]


def value_in(d: dict, f: Field, kind: type[Camera] | None = None):
    """The value of ``f`` in the scene-file dict ``d`` of its section (sub-tables nested),
    else its preset for ``kind`` (else its default)."""
    sub = (d.get(f.table) or {}) if f.table else d
    return sub[f.key] if f.key in sub else f.preset_for(kind)


def value_of(obj, f: Field):
    """The value of ``f`` on the object built from its section (a camera, the volume, the
    reconstruction settings; a measurement field: on the ``Measurement``)."""
    t = table(f.section, f.table)
    holder = obj
    if t.attr:
        assert t.build is not None, f"table {f.section}.{f.table} is held in {t.attr!r} but builds no object"
        if not isinstance(obj, t.build):
            holder = getattr(obj, t.attr)
    return getattr(holder, f.attr)
