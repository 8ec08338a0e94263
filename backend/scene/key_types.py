"""What a key of the scene file is: the record classes of the schema table (``Field``: one
key; ``Table``: a section or sub-table), the type tags and units its entries use, the
vocabularies of its choices, and the per-value checks some keys add.  The table itself
(``FIELDS``, ``TABLES``), which uses them, is ``schema.py``.
"""
from __future__ import annotations

import builtins
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..model.cameras import Camera


class _Required:
    def __repr__(self):
        return "REQUIRED"


REQUIRED: Any = _Required()

# field types
NUMBER, INTEGER, VECTOR, NUMBERS, CHOICE, STRING, BOOLEAN, PATH = (
    "number", "integer", "vector", "numbers", "choice", "string", "boolean", "path")
MM, DEG, NONE = "mm", "deg", ""

POTENTIALS = ("quadratic", "huber", "fair")
#: how a camera file is turned against the upright picture (docs/model.md, "Images")
ORIENTATIONS = ("upright", "rotate180", "flip_rows", "flip_cols", "transpose")
SUPPORT_WORDS = ("auto", "none")
SUPPORT_FILE_EXTENSIONS = (".npy", ".vdb")
BAYER_CHANNELS = ("red", "green", "blue")
#: a Bayer mosaic's colours at (row 0, col 0), (0, 1), (1, 0), (1, 1) of the file
BAYER_PATTERNS = ("RGGB", "GRBG", "GBRG", "BGGR")
IMAGE_CHANNELS = ("R", "G", "B")


@dataclass(frozen=True)
class Field:
    """One key of the scene file.  ``attr``: the attribute it sets on the object built
    from its table (default: the key); ``prop``: its Blender property (default: the
    table's prefix + ``attr``)."""
    section: str
    table: str | None
    key: str
    type: str
    help: str
    default: Any = REQUIRED
    unit: str = NONE
    size: int = 0                       # vectors: number of elements
    integers: bool = False              # vectors of integers
    positive: bool = False
    nonnegative: bool = False
    minimum: int | None = None          # integers
    choices: tuple = ()
    choice_labels: tuple = ()           # Blender labels of the choices (default: capitalized)
    check: Callable[[Any], str | None] | None = None   # extra per-value check: what was expected
    excluded_by: str | None = None      # a key of the same table that, when given, replaces this one
    label: str = ""
    attr: str = ""
    prop: str = ""
    preset: Any = None                  # for a new Blender object: a value, or {camera class: value}
    none_means: str = ""                # optional fields without a value: what that means (Blender: 0)
    image_plane: bool = False           # the lens-to-image-plane distance of the kinds it applies to
    in_blender: bool = True             # False: kept by the Blender object itself (name, pose, centre)
    digits: int = 3                     # Blender display precision
    soft_max: int | None = None         # Blender slider range
    shown_if: tuple[str, tuple] | None = None   # Blender: drawn only when key has one of the values
    omit_default: bool = False          # not written at its default (a later key: older files stay as they were)

    def __post_init__(self):
        object.__setattr__(self, "attr", self.attr or self.key)
        if not self.label:
            object.__setattr__(self, "label", self.key.replace("_", " ").capitalize())

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def path(self) -> str:
        return ".".join(p for p in (self.section, self.table, self.key) if p)

    # ``builtins.type``: in this class body ``type`` is the field above
    def preset_for(self, kind: builtins.type[Camera] | None = None):
        """The value a new Blender object of ``kind`` starts with."""
        if isinstance(self.preset, dict):
            if kind is None or kind not in self.preset:
                return next(iter(self.preset.values()))
            return self.preset[kind]
        if self.preset is not None:
            return self.preset
        return None if self.required else self.default

    @property
    def description(self) -> str:
        """The help text with its unit, and what 0 means where 0 stands for 'not given'."""
        text = self.help + (f" ({self.unit})" if self.unit else "")
        return text + (f"; 0: {self.none_means}" if self.none_means else "")


@dataclass(frozen=True)
class Table:
    """A section of the scene file or a sub-table of one.  ``build``: the class made from
    its fields (None: they go straight to the section's object); ``attr``: the attribute
    of the section's object holding it (the kinds without it have no such table)."""
    section: str
    key: str | None
    required: bool = True
    build: type | None = None
    attr: str | None = None
    prefix: str = ""                    # of its fields' Blender properties
    label: str = ""                     # Blender: drawn in a box of this title
    geometry: bool = False              # its fields change the camera/volume drawn in Blender
    array: bool = False                 # [[section]]: a list of tables


def name_check(name):
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        return "a non-empty name of letters, digits, '_' or '-'"
    return None


def support_check(value):
    if value in SUPPORT_WORDS or str(value).lower().endswith(SUPPORT_FILE_EXTENSIONS):
        return None
    return f"one of {', '.join(map(repr, SUPPORT_WORDS))} or a volume file ({', '.join(SUPPORT_FILE_EXTENSIONS)})"


def pattern_check(value):
    """A ``str.format`` pattern naming only ``{camera}`` and ``{frame}`` (with a format spec)."""
    import string
    try:
        names = {name for _, name, _, _ in string.Formatter().parse(value) if name is not None}
        value.format(camera="c", frame=0)
    except (ValueError, IndexError, KeyError, TypeError):
        names = {"?"}
    if "camera" not in names or not names <= {"camera", "frame"}:
        return ("a file pattern with {camera} and optionally {frame} (a format such as {frame:04d}), "
                "e.g. \"images/{camera}/{frame:04d}.tif\"")
    return None
