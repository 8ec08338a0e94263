"""Where the add-on's files live, and how their names are kept in the .blend.

* A file name the add-on keeps (the scene file, its base folder, measured images, the
  phantom file, the output folder, the source of an image) is stored relative to the
  .blend (``//…``, Blender's own convention) once the .blend has a place, and absolute
  before the first save; so a project folder can be moved or copied whole.
* Saving to a new place rewrites these names so they still name the same files
  (``remap``, run by a ``save_pre`` handler), as Blender does with its own file paths
  (images, volumes): nothing is moved or copied.
* Outputs go to the scene's *Output folder*, else ``flame_tomography_out/<blend name>/``
  beside the .blend, else, for a file never saved, a folder of this Blender session
  (``session_dir``: one per process, so two Blenders never write into each other's).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import bpy

_session_dir: Path | None = None
OUTPUT_FOLDER = "flame_tomography_out"


def session_dir() -> Path:
    """This Blender session's folder for the outputs of an unsaved file (made on first use,
    kept after Blender quits: results may still be referenced from a later saved file)."""
    global _session_dir
    if _session_dir is None or not _session_dir.is_dir():
        _session_dir = Path(tempfile.mkdtemp(prefix=f"flame_tomography_session_{os.getpid()}_"))
    return _session_dir


def blend_dir(blend_path: str | None = None) -> str | None:
    """The folder of the .blend (``blend_path``, default the open file), None before the first save."""
    p = bpy.data.filepath if blend_path is None else blend_path
    return os.path.dirname(os.path.abspath(p)) if p else None


def absolute(path: str, base: str | None = None, blend: str | None = None) -> str:
    """The absolute form of a stored name: ``//…`` against the .blend's folder (``blend``,
    default the open file's), a plain relative name against ``base`` (default: the .blend's
    folder, else the working folder)."""
    if not path:
        return path
    folder = blend_dir() if blend is None else blend
    if path.startswith("//"):
        p = os.path.join(folder or os.getcwd(), path[2:])
    elif os.path.isabs(path):
        p = path
    else:
        p = os.path.join(base or folder or os.getcwd(), path)
    return os.path.normpath(p)


def relative_to(path: str, folder: str) -> str:
    """``path`` (absolute) as ``//…`` relative to ``folder``; absolute where no relative
    name exists (another drive)."""
    try:
        rel = os.path.relpath(path, folder)
    except ValueError:
        return path
    return "//" + ("" if rel == os.curdir else rel.replace(os.sep, "/"))


def stored(path) -> str:
    """How the add-on keeps the file name ``path`` (absolute, or relative to the working
    folder): relative to the .blend when it has a place, else absolute."""
    if not path:
        return ""
    p = absolute(str(path))
    folder = blend_dir()
    return relative_to(p, folder) if folder else p


def in_session_dir(path: str) -> bool:
    """Whether a stored name points into this Blender session's temporary output folder."""
    if _session_dir is None or not path:
        return False
    p = Path(absolute(path))
    return p == _session_dir or _session_dir in p.parents


def output_dir(scene) -> Path:
    """Where results go: the scene's Output folder, else beside the .blend, else this
    session's folder."""
    s = scene.flametomo.output_dir
    if s:
        return Path(absolute(s))
    folder = blend_dir()
    if folder:
        return Path(folder) / OUTPUT_FOLDER / Path(bpy.data.filepath).stem
    return session_dir()


def describe(folder) -> str:
    """A folder as reports name it, saying when it is only this Blender session's."""
    text = str(folder)
    if in_session_dir(text):
        text += " (this Blender session's folder: the .blend is not saved yet)"
    return text


def output_note(scene) -> str | None:
    """What the panel says about the output folder when it is only this Blender session's."""
    if scene.flametomo.output_dir or bpy.data.filepath:
        return None
    return (f"unsaved file: outputs go to this Blender session's folder {session_dir()}; save the .blend "
            f"to keep them beside it")


# -----------------------------------------------------------------------------
# The names the add-on keeps, and their rewriting when the .blend moves

def _path_fields():
    from ..backend.scene import schema
    def names(section, table=...):
        return [schema.prop_name(f) for f in schema.fields(section, table) if f.in_blender and f.type == schema.PATH
                and (table is not ... or not schema.table(f.section, f.table).array)]
    out = {section: names(section) for section in ("camera", "volume", "phantom")}
    out["occluder"] = names("camera", schema.OCCLUDER.key)
    return out


def path_slots():
    """(holder, attribute or key, is_custom_property) of every file name the add-on keeps in
    the open file."""
    fields = _path_fields()
    for scene in bpy.data.scenes:
        s = getattr(scene, "flametomo", None)
        if s is not None:
            for attr in ("output_dir", "scene_file", "base_dir"):
                yield s, attr, False
    for ob in bpy.data.objects:
        ft = getattr(ob, "flametomo", None)
        if ft is None:
            continue
        if ft.role == "CAMERA":
            for attr in fields["camera"]:
                yield ft.camera, attr, False
        elif ft.role == "VOLUME":
            for attr in fields["volume"] + fields["phantom"]:
                yield ft.volume, attr, False
        elif ft.role == "OCCLUDER":
            for attr in fields["occluder"]:
                yield ft.occluder, attr, False
        if "flametomo_files" in ob:
            yield ob, "flametomo_files", True
    for img in bpy.data.images:
        if "flametomo_file" in img:
            yield img, "flametomo_file", True


def _get(holder, attr, custom):
    return str(holder[attr]) if custom else getattr(holder, attr)


def _set(holder, attr, custom, value):
    if custom:
        holder[attr] = value
    else:
        setattr(holder, attr, value)


def remap(old_blend: str | None, new_blend: str, first_save: bool):
    """Rewrite the kept names for a .blend that goes from ``old_blend`` to ``new_blend``:
    ``//`` names so they name the same files from the new folder; on a first save
    (``first_save``) absolute names become ``//`` ones too (Blender's rule for its own
    paths).  Names relative to a scene's base folder follow that folder."""
    new_dir = blend_dir(new_blend)
    old_dir = blend_dir(old_blend) if old_blend else None
    if not new_dir:
        return
    for holder, attr, custom in path_slots():
        value = _get(holder, attr, custom)
        if not value:
            continue
        if value.startswith("//"):
            if old_dir is None or old_dir == new_dir:
                continue
            full = absolute(value, blend=old_dir)
        elif os.path.isabs(value) and first_save:
            full = value
        else:
            continue
        _set(holder, attr, custom, relative_to(full, new_dir))


_before_save: dict = {}


@bpy.app.handlers.persistent
def _save_pre(filepath="", *args):
    old = bpy.data.filepath
    _before_save["old"] = old
    if filepath and os.path.abspath(filepath) != os.path.abspath(old or ""):
        _before_save["names"] = [(h, a, c, _get(h, a, c)) for h, a, c in path_slots()]
        remap(old or None, filepath, first_save=not old)
    else:
        _before_save.pop("names", None)


@bpy.app.handlers.persistent
def _save_post(filepath="", *args):
    """A copy saved elsewhere (``save_as_mainfile(copy=True)``): the open file keeps its
    place, so its names go back to what they were."""
    names = _before_save.pop("names", None)
    if names is not None and filepath and os.path.abspath(bpy.data.filepath or "") != os.path.abspath(filepath):
        for h, a, c, value in names:
            try:
                _set(h, a, c, value)
            except ReferenceError:
                pass


HANDLERS = ((bpy.app.handlers.save_pre, _save_pre), (bpy.app.handlers.save_post, _save_post))


def _ours(fn, like) -> bool:
    """The same handler, possibly from an earlier copy of the module (a reinstalled extension)."""
    module = str(getattr(fn, "__module__", ""))
    return getattr(fn, "__name__", None) == like.__name__ and module.endswith(".addon.paths") \
        and "flame_tomography" in module


def attach():
    detach()
    for handlers, fn in HANDLERS:
        handlers.append(fn)


def detach():
    for handlers, fn in HANDLERS:
        for h in [h for h in handlers if h is fn or _ours(h, fn)]:
            handlers.remove(h)
