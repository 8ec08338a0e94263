"""Scene-file values as Blender properties hold them, and back, by the schema's field types.

The enum identifiers of camera kinds (``kind.upper()``) and of an optional choice left out
(``NONE_ITEM``), focal-length lists as text, file names relative to the scene's base
folder: what ``sync`` (the whole set-up), ``drawing`` (the microlens array) and the
panels share, below all of them.
"""
from __future__ import annotations

import math
import os

from ..backend.model.cameras import CAMERA_KINDS
from ..backend.scene import schema
from ..backend.scene.scene import SceneError
from . import paths
from .units import tidy

NONE_ITEM = "NONE"          # the enum item of an optional choice left out of the file


def camera_kind_items():
    """The Blender enum of ``CAMERA_KINDS``; identifiers ``kind.upper()`` (stored in .blend files)."""
    return [(name.upper(), name.replace("_", " ").capitalize(), (cls.__doc__ or "").split("\n")[0].replace("``", ""))
            for name, cls in CAMERA_KINDS.items()]


CAMERA_KIND_ITEMS = camera_kind_items()


def kind_id(kind: type) -> str:
    """The Blender enum identifier of a camera class."""
    return kind.kind.upper()


def kind_class(c) -> type:
    """The camera class of a camera property group (or of an enum identifier)."""
    return CAMERA_KINDS[(c if isinstance(c, str) else c.kind).lower()]


def excluded_item(f: schema.Field) -> str:
    """The enum item of a choice that stands for the field replacing it (the phantom's FILE)."""
    return f.excluded_by.upper()


def format_numbers(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def parse_focal_lengths(text: str):
    """The comma-separated focal lengths, or None when the text is not a list of positive numbers."""
    try:
        values = tuple(float(v) for v in text.replace(";", ",").split(",") if v.strip())
    except ValueError:
        return None
    if not values or any(not math.isfinite(v) or v <= 0 for v in values):
        return None
    return values


def _rebase(path: str, old_base, new_base) -> str:
    """A file name of the scene as it should appear in a scene file in ``new_base``."""
    if not path:
        return path
    if new_base is None and not path.startswith("//"):
        return path
    full = paths.absolute(path, old_base)
    if new_base is None:
        return full
    try:
        return os.path.relpath(full, new_base).replace(os.sep, "/")
    except ValueError:          # another drive (Windows)
        return full


def base_dir(scene) -> str:
    """The folder the scene's relative file names refer to: the imported scene file's
    (kept relative to the .blend), else the .blend's, else the working folder."""
    s = scene.flametomo.base_dir
    if s:
        return paths.absolute(s)
    return paths.blend_dir() or os.getcwd()


def replaced_choice(f: schema.Field):
    """The choice field that ``f`` stands in for when chosen (the phantom's file), or None."""
    return next((g for g in schema.fields(f.section, f.table) if g.excluded_by == f.key), None)


def property_value(f: schema.Field, value):
    """A scene-file value as the Blender property of ``f`` holds it."""
    if f.type == schema.NUMBER:
        return 0.0 if value is None else float(value)
    if f.type == schema.INTEGER:
        return int(value)
    if f.type == schema.VECTOR:
        return [int(v) if f.integers else float(v) for v in value]
    if f.type == schema.NUMBERS:
        return format_numbers(value)
    if f.type == schema.CHOICE:
        return NONE_ITEM if value is None else value
    if f.type in (schema.STRING, schema.PATH):
        return value or ""
    return value


def file_value(f: schema.Field, holder, where: str, scene=None, target_dir=None):
    """The scene-file value of the Blender property of ``f`` on ``holder`` (None: left out)."""
    v = getattr(holder, schema.prop_name(f))
    if f.excluded_by is not None and v == excluded_item(f):
        return None
    other = replaced_choice(f)
    if other is not None and getattr(holder, schema.prop_name(other)) != excluded_item(other):
        return None
    if f.type == schema.NUMBER:
        return None if f.default is None and v <= 0 else tidy(v)
    if f.type == schema.INTEGER:
        return int(v)
    if f.type == schema.VECTOR:
        return [int(e) if f.integers else tidy(e) for e in v]
    if f.type == schema.NUMBERS:
        values = parse_focal_lengths(v)
        if values is None:
            raise SceneError(f"{where}.{f.key} = {v!r}: expected comma-separated positive numbers")
        return [tidy(e) for e in values]
    if f.type == schema.CHOICE:
        return None if v == NONE_ITEM else v
    if f.type == schema.PATH:
        return _rebase(v, base_dir(scene), target_dir) if v else None
    if f.type == schema.STRING:
        return v or None
    if f.type == schema.BOOLEAN:
        return bool(v)
    return v
