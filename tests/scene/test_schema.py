"""The schema table (backend/scene/schema.py): every field round-trips, every bound is enforced
with a message naming the key, and the defaults live in the table only."""
from __future__ import annotations

import copy
import dataclasses

import pytest
from scenes import full_scene

from flame_tomography.backend.model.cameras import CAMERA_KINDS, MicrolensArray, ModelSettings
from flame_tomography.backend.model.volume import VolumeGrid
from flame_tomography.backend.scene import schema
from flame_tomography.backend.scene.scene import (
    Measurement,
    PhantomSpec,
    ReconstructionSettings,
    Scene,
    SceneError,
    SequenceSpec,
    dumps_toml,
)


def _locations(f: schema.Field, d: dict):
    """The tables of ``d`` holding ``f`` (one per camera of a kind it applies to; each of a
    camera's [[camera.occluder]] tables)."""
    sections = d[f.section] if isinstance(d[f.section], list) else [d[f.section]]
    for sec in sections:
        if f.section == "camera" and not schema.applies(f, CAMERA_KINDS[sec["kind"]]):
            continue
        if f.table == schema.OCCLUDER.key:
            yield from sec.get(f.table, [])
        else:
            yield sec[f.table] if f.table else sec


def test_full_scene_sets_every_field_to_a_non_default_value():
    scenes = (full_scene(), full_scene(phantom_file=True))
    for f in schema.FIELDS:
        values = [t[f.key] for d in scenes for t in _locations(f, d) if f.key in t]
        assert values, f"{f.path} is not in the full scenes"
        if not f.required and f.default is not None:
            assert any(v != schema._plain(f.default) for v in values), f"{f.path} only at its default"


@pytest.mark.parametrize("phantom_file", [False, True])
def test_every_field_round_trips_dict_and_toml(tmp_path, phantom_file):
    d = full_scene(phantom_file)
    sc = Scene.from_dict(d)
    assert sc.to_dict() == d
    p = tmp_path / "full.toml"
    sc.save(p)
    assert Scene.load(p).to_dict() == d
    assert Scene.from_dict(sc.to_dict()).to_dict() == d


def test_minimal_scene_gets_the_table_defaults():
    """Only the required keys: every optional field reads back as its default."""
    d = {"volume": {"shape": [4, 4, 4], "voxel_size": [1.0, 1.0, 1.0]},
         "camera": [schema.example_camera(kind, name=f"c{i}", position=[0.0, 0.0, -400.0], look_at=[0.0, 0.0, 0.0])
                    for i, kind in enumerate(CAMERA_KINDS.values())]}
    sc = Scene.from_dict(d)
    objects = {"volume": sc.volume, "phantom": sc.phantom, "reconstruction": sc.reconstruction}
    assert sc.sequence is None                      # an optional section: absent, not defaulted
    assert sc.windows == []                         # no [[window]]: nothing blocks a line of sight
    for f in schema.FIELDS:
        if f.required or f.section in ("sequence", "window"):
            continue
        if f.section == "camera":
            for cam in sc.cameras:
                if not schema.applies(f, type(cam)):
                    continue
                if f.table == schema.OCCLUDER.key:          # a list of tables: none by default
                    assert cam.occluders == (), f.path
                elif f.table == "measurement":
                    assert getattr(sc.measurements[cam.name], f.attr) == f.default, f.path
                else:
                    assert schema.value_of(cam, f) == f.default, f.path
        else:
            assert getattr(objects[f.section], f.attr) == f.default, f.path


def test_dataclass_defaults_are_the_tables():
    built = {("phantom", None): PhantomSpec(), ("reconstruction", None): ReconstructionSettings(),
             ("sequence", None): SequenceSpec("images/{camera}/{frame}.tif", 5),
             ("camera", "measurement"): Measurement(), ("camera", "model"): ModelSettings(),
             ("volume", None): VolumeGrid((1, 1, 1), (1.0, 1.0, 1.0)),
             ("camera", "microlens_array"): MicrolensArray(1.0, 1.0, 0.1, (1.0,))}
    for f in schema.FIELDS:
        obj = built.get((f.section, f.table))
        if obj is not None and not f.required:
            assert getattr(obj, f.attr) == f.default, f.path
    # the one that had drifted between the add-on and the backend
    assert schema.field_at("camera", "model", "rotation_oversample").default == ModelSettings().rotation_oversample


def _bad_values(f: schema.Field):
    """Values of ``f`` out of its bounds or of the wrong type."""
    if f.type == schema.NUMBER:
        yield "x"
        yield float("inf")
        if f.positive:
            yield 0.0
        if f.nonnegative:
            yield -1.0
    elif f.type == schema.INTEGER:
        yield 1.5
        yield True
        if f.minimum is not None:
            yield f.minimum - 1
    elif f.type == schema.VECTOR:
        yield [1] * (f.size + 1)
        yield ["a"] * f.size
        if f.integers:
            yield [1.5] * f.size
        if f.positive:
            yield [0] * f.size
    elif f.type == schema.NUMBERS:
        yield []
        yield "3.0"
        if f.positive:
            yield [3.0, -1.0]
    elif f.type == schema.CHOICE:
        yield "no-such-choice"
    elif f.type in (schema.STRING, schema.PATH):
        yield 5
    elif f.type == schema.BOOLEAN:
        yield "yes"
    if f.check is not None:
        yield ""


CASES = [(f, v) for f in schema.FIELDS for v in _bad_values(f)]


@pytest.mark.parametrize("f,value", CASES, ids=[f"{f.path}={v!r}" for f, v in CASES])
def test_out_of_bounds_value_is_rejected_naming_the_key(f, value):
    d = full_scene()
    (target, *_) = _locations(f, d)
    target[f.key] = value
    with pytest.raises(SceneError) as err:
        Scene.from_dict(d)
    message = str(err.value)
    assert f".{f.key} = " in message and message.startswith(f.section), message


@pytest.mark.parametrize("f", [f for f in schema.FIELDS if f.required], ids=lambda f: f.path)
def test_missing_required_key_is_named(f):
    d = full_scene()
    (target, *_) = _locations(f, d)
    del target[f.key]
    with pytest.raises(SceneError, match=rf"\.{f.key}: missing \(required\)"):
        Scene.from_dict(d)


@pytest.mark.parametrize("f,value", [(f, v) for f, v in CASES if f.section == "reconstruction"],
                         ids=[f"{f.key}={v!r}" for f, v in CASES if f.section == "reconstruction"])
def test_settings_built_in_code_get_the_parsers_message(f, value):
    d = full_scene()
    d["reconstruction"][f.key] = value
    with pytest.raises(SceneError) as parsed:
        Scene.from_dict(d)
    with pytest.raises(SceneError) as built:
        schema.validate_reconstruction(dataclasses.replace(ReconstructionSettings(), **{f.attr: value}))
    assert str(built.value) == str(parsed.value)


def test_valid_settings_built_in_code_pass():
    s = ReconstructionSettings(iterations=3, beta=0.0, potential="fair")
    assert schema.validate_reconstruction(s) is s


def test_fields_of_another_kind_are_named_with_the_kind_they_belong_to():
    d = full_scene()
    d["camera"][1]["microlens_array"] = copy.deepcopy(d["camera"][0]["microlens_array"])
    with pytest.raises(SceneError, match=r'camera\[side-1\]\.microlens_array = .*no microlens_array for a '
                                         r'single_lens camera \(use kind = "plenoptic"\)'):
        Scene.from_dict(d)
    d = full_scene()
    d["camera"][0]["detector"]["distance"] = 31.3
    with pytest.raises(SceneError, match=r'camera\[plen_a\]\.detector\.distance = 31.3: expected no distance '
                                         r'for a plenoptic camera \(use kind = "single_lens" or "coded_mask"\)'):
        Scene.from_dict(d)


def test_phantom_kind_and_file_exclude_each_other():
    d = full_scene(phantom_file=True)
    d["phantom"]["kind"] = "torch"
    with pytest.raises(SceneError, match=r"phantom\.kind = 'torch': expected no kind beside file"):
        Scene.from_dict(d)


def test_window_checks():
    d = full_scene()
    d["window"][0]["normal"] = [0.0, 0.0, 0.0]
    with pytest.raises(SceneError, match=r"window\[port_a\]\.normal = \[0\.0, 0\.0, 0\.0\]: expected a non-zero"):
        Scene.from_dict(d)
    d = full_scene()
    d["window"][0]["up"] = [0.0, 0.0, -3.0]
    with pytest.raises(SceneError, match=r"window\[port_a\]\.up = .*not parallel to normal"):
        Scene.from_dict(d)
    d = full_scene()
    d["window"][1]["name"] = "port_a"
    with pytest.raises(SceneError, match=r"window\[1\]\.name = 'port_a': expected a unique name"):
        Scene.from_dict(d)
    d = full_scene()
    d["window"][1]["sise"] = [1.0, 2.0]
    with pytest.raises(SceneError, match=r"window\[port-b\]\.sise: unknown key \(did you mean 'size'\?\)"):
        Scene.from_dict(d)


def test_cross_field_checks():
    d = full_scene()
    d["camera"][1]["look_at"] = d["camera"][1]["position"]
    with pytest.raises(SceneError, match=r"camera\[side-1\]\.look_at = .*a point different from position"):
        Scene.from_dict(d)
    d = full_scene()
    d["camera"][0]["microlens_array"]["pitch"] = 0.15
    with pytest.raises(SceneError, match=r"microlens_array\.pitch = 0\.15: expected a pitch >= 2 \* radius"):
        Scene.from_dict(d)


def test_known_keys_are_the_tables():
    cam = schema.known_keys("camera")
    top = schema.known_keys(None)
    assert set(top) == {"volume", "phantom", "camera", "reconstruction", "sequence", "window"}
    assert top["camera"] is None and top["window"] is None
    assert cam[schema.OCCLUDER.key] is None                    # an array of tables, like [[camera]]
    for f in schema.FIELDS:
        if f.table == schema.OCCLUDER.key:
            continue
        if f.section == "camera":
            assert (f.key in cam[f.table]) if f.table else (cam[f.key] is None), f.path
        elif f.section == "window":                  # an array of tables, like [[camera]]
            assert schema.known_keys("window")[f.key] is None, f.path
        else:
            assert f.key in top[f.section], f.path


def test_every_camera_kind_has_an_image_plane_and_a_preset_camera():
    """Presets make a valid camera of each kind, focused at a finite distance."""
    for name, kind in CAMERA_KINDS.items():
        cam = schema.preset_camera(kind)
        assert type(cam) is kind and cam.kind == name
        image_plane = schema.value_of(cam, schema.image_plane_field(kind))
        assert cam.focal_length < image_plane <= cam.lens_to_detector


def test_help_text_and_blender_names_are_unique_per_group():
    for section in ("camera", "volume", "reconstruction"):
        flds = schema.fields(section) + (schema.fields("phantom") if section == "volume" else [])
        names = [schema.prop_name(f) for f in flds if f.in_blender]
        assert len(names) == len(set(names))
    assert all(f.help for f in schema.FIELDS)


def test_toml_writer_writes_every_type():
    d = full_scene()
    import tomllib
    assert tomllib.loads(dumps_toml(d)) == d
