"""Sequences in Blender (issue 14), headless: *Reconstruct Sequence* on a scene file with a
[sequence] of tracer frames (a flame that rises), *Load Sequence*: one Volume object whose
frame follows the timeline, isosurfaces that follow it, all kept through save and reopen."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import sequence_data as sd

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def frames(request, tmp_path_factory):
    """The recorded frames (tracer images cached in the pytest cache, as tests/sequence does; a
    temporary folder with ``-p no:cacheprovider``)."""
    cache = getattr(request.config, "cache", None)
    folder = cache.mkdir("flame_tomography_sequence") if cache is not None else tmp_path_factory.mktemp("sequence")
    return sd.recorded_frames(folder, frames=4)


def _objects(bpy, role):
    return [ob for ob in bpy.context.scene.objects if ob.flametomo.role == role]


def _frame_file(bpy, vol_ob) -> str:
    """The file the evaluated volume reads at the current frame."""
    return vol_ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.grids.frame_filepath


def _iso_y_range(bpy, iso):
    """(lowest, highest) world y of an isosurface's vertices at the current frame, in mm."""
    from flame_tomography.addon.units import mm_per_unit
    dg = bpy.context.evaluated_depsgraph_get()
    ev = iso.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        y = np.array([(ev.matrix_world @ v.co)[1] for v in me.vertices]) * mm_per_unit(bpy.context.scene)
    finally:
        ev.to_mesh_clear()
    assert y.size, f"{iso.name}: no vertices at frame {bpy.context.scene.frame_current}"
    return float(y.min()), float(y.max())


def _voxel_y_range(volume, level):
    """(lowest, highest) y (mm) of the centres of the voxels at or above ``level``."""
    j = np.nonzero((volume >= level).any(axis=(0, 2)))[0]
    y = (j - (volume.shape[1] - 1) / 2) * sd.VOXEL
    return float(y.min()), float(y.max())


def test_reconstruct_and_load_a_sequence_that_follows_the_timeline(fresh, tmp_path, frames):
    pytest.importorskip("distributed")
    bpy = fresh
    from flame_tomography.addon.operators import sequence
    scene_file = sd.write_sequence(tmp_path / "data", frames[:4])
    assert bpy.ops.flametomo.import_scene(filepath=str(scene_file)) == {"FINISHED"}
    scene = bpy.context.scene
    s = scene.flametomo
    assert s.sequence_pattern == "images/{camera}/{frame:04d}.tif" and s.sequence_last == 3
    s.output_dir = str(tmp_path / "out")
    s.iso_fractions = (0.0, 0.4, 0.0)                      # one isosurface: the flame's body
    assert bpy.ops.flametomo.reconstruct_sequence() == {"FINISHED"}
    folder = tmp_path / "out" / "sequence"
    assert sorted(p.name for p in folder.glob("recon_*.vdb")) == [f"recon_{k:04d}.vdb" for k in range(4)]

    (vol_ob,) = _objects(bpy, "RESULT")
    vol = vol_ob.data
    assert vol.is_sequence and vol.frame_duration == 4 and (scene.frame_start, scene.frame_end) == (0, 3)
    (iso,) = _objects(bpy, "ISOSURFACE")
    recon = [np.load(folder / f"recon_{k:04d}.npy") for k in range(4)]
    level = 0.4 * max(float(v.max()) for v in recon)         # the levels: fractions of the sequence's maximum
    ranges = []
    for k in range(4):
        scene.frame_set(k)
        assert _frame_file(bpy, vol_ob).endswith(f"recon_{k:04d}.vdb")
        ranges.append(_iso_y_range(bpy, iso))
        lo, hi = _voxel_y_range(recon[k], level)
        # the surface lies between the last voxel centre above the level and the next one
        assert lo - sd.VOXEL <= ranges[-1][0] <= lo + 1e-3 and hi - 1e-3 <= ranges[-1][1] <= hi + sd.VOXEL, \
            (k, ranges[-1], (lo, hi))
    assert ranges[3][1] - ranges[0][1] >= 0.5                # the flame rose 0.75 mm: so did its isosurface

    blend = tmp_path / "flame.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    (vol_ob,) = _objects(bpy, "RESULT")
    (iso,) = _objects(bpy, "ISOSURFACE")
    assert vol_ob.data.is_sequence and list(vol_ob["flametomo_frames"]) == [0, 1, 2, 3]
    scene.frame_set(3)
    assert _frame_file(bpy, vol_ob).endswith("recon_0003.vdb")
    assert _iso_y_range(bpy, iso) == pytest.approx(ranges[3], abs=1e-4)

    # Load Sequence on the folder gives the same object again (replacing it)
    assert bpy.ops.flametomo.load_sequence(filepath=str(folder / "sequence.json")) == {"FINISHED"}
    (again,) = _objects(bpy, "RESULT")
    assert again.data.is_sequence and again.data.frame_start == 0
    assert sequence.sequence_frames(folder)[0] == [0, 1, 2, 3]

    # the project folder moved elsewhere, the original gone: the frames still follow the timeline
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    moved = tmp_path.parent / f"{tmp_path.name}_moved"
    shutil.copytree(tmp_path, moved)
    shutil.rmtree(tmp_path)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "flame.blend"))
    (vol_ob,) = _objects(bpy, "RESULT")
    (iso,) = _objects(bpy, "ISOSURFACE")
    bpy.context.scene.frame_set(3)
    frame_file = Path(bpy.path.abspath(_frame_file(bpy, vol_ob)))
    assert frame_file.is_file() and moved in frame_file.parents and frame_file.name == "recon_0003.vdb"
    assert _iso_y_range(bpy, iso) == pytest.approx(ranges[3], abs=1e-4)


def test_reconstruct_sequence_without_a_pattern_or_dask_says_what_to_do(fresh, monkeypatch):
    bpy = fresh
    from flame_tomography.addon.operators import sequence
    from flame_tomography.backend.scene.scene import SceneError
    with pytest.raises(SceneError, match="set the Sequence pattern"):
        sequence.ReconstructSequenceJob.from_blender(bpy.context.scene)
    bpy.context.scene.flametomo.sequence_pattern = "images/{camera}/{frame:04d}.tif"
    monkeypatch.setattr(sequence, "have_dask", lambda: False)
    with pytest.raises(SceneError, match=r"needs Dask.*pip install \"dask\[distributed\]\".*reconstruct-sequence"):
        sequence.ReconstructSequenceJob.from_blender(bpy.context.scene)


def test_cancel_keeps_the_frames_written(fresh, tmp_path, frames):
    """Cancel (Esc) while the sequence runs in its worker thread: the frames written stay, the
    rest is cancelled, and what was written is loaded as the sequence."""
    pytest.importorskip("distributed")
    bpy = fresh
    import time

    from flame_tomography.addon import jobs
    from flame_tomography.addon.operators import sequence
    assert bpy.ops.flametomo.import_scene(filepath=str(sd.write_sequence(tmp_path / "data", frames[:4]))) \
        == {"FINISHED"}
    scene = bpy.context.scene
    scene.flametomo.output_dir = str(tmp_path / "out")
    scene.flametomo.iterations = 60                       # frames slow enough to cancel between
    job = sequence.ReconstructSequenceJob.from_blender(scene).start()
    deadline = time.time() + 120
    while job.status()["done"] < 1 and job.running and time.time() < deadline:
        time.sleep(0.05)
    job.cancel()
    assert job.wait(120)
    assert job.state == "cancelled", job.error
    done = job.result.frames_done
    assert 1 <= len(done) < 4 and job.result.cancelled
    reports = job.finish(bpy.context)
    assert any("sequence cancelled" in text for _, text in reports) and jobs.active() is None
    (vol_ob,) = _objects(bpy, "RESULT")
    assert sorted(vol_ob["flametomo_frames"]) == sorted(done)
