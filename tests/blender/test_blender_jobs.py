"""Jobs and the operators around them: every operator's poll, description and property
descriptions; a running job locks what it reads; its result goes only into its own set-up;
the progress estimate; no orphan data after repeated runs; the General template's cube."""
from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest
from blender_helpers import SMALL3, check_operators

pytestmark = pytest.mark.blender


def test_every_operator_has_poll_a_description_and_described_properties(bpy):
    """Each FLAMETOMO operator: its own ``poll``, a description (the tooltip), a description
    on every property; the ones that change the file are one undo step."""
    from flame_tomography import addon
    check_operators(bpy, addon)


def _refusal(op, **kw) -> str:
    """The message a refused operator gives (its poll's ``poll_message_set``)."""
    with pytest.raises(RuntimeError) as e:
        op(**kw)
    text = str(e.value)
    assert "context is incorrect" not in text, text
    return text


def _held(job):
    """``job`` with its worker held at the start until the returned event is set (so the test
    sees it running, however fast the machine)."""
    gate = threading.Event()
    work = job.work
    job.work = lambda: (gate.wait(60), work())[1]
    return gate


def test_a_running_job_locks_its_setup_and_other_jobs(fresh, quick):
    """While Reconstruct runs (its worker started, not waited for), Load Sample Scene, Import
    Images, Simulate, Preview, Add Camera, Export Scene and Keep Results are refused by their
    poll, each with a reason; Cancel is allowed.  Afterwards the result lands in its own
    set-up and the operators are available again."""
    bpy, scene = fresh, quick()
    from flame_tomography.addon import jobs, results
    from flame_tomography.addon.operators import reconstruct
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    assert not bpy.ops.flametomo.cancel_job.poll()
    assert "no job is running" in _refusal(bpy.ops.flametomo.cancel_job)
    assert "no finished reconstruction" in _refusal(bpy.ops.flametomo.keep_results)

    job = reconstruct.ReconstructJob.from_blender(scene)
    gate = _held(job)
    job.start()
    try:
        assert jobs.running() is job
        for op, kw, uses in ((bpy.ops.flametomo.load_sample_scene, {"name": SMALL3.stem}, "its set-up"),
                             (bpy.ops.flametomo.import_images, {}, "its images"),
                             (bpy.ops.flametomo.simulate, {}, "one job at a time"),
                             (bpy.ops.flametomo.preview, {}, "one job at a time"),
                             (bpy.ops.flametomo.evaluate_setup, {}, "one job at a time"),
                             (bpy.ops.flametomo.add_camera, {}, "its set-up"),
                             (bpy.ops.flametomo.sync, {}, "its set-up"),
                             (bpy.ops.flametomo.export_scene, {"filepath": "/nonexistent/x.toml"}, "scene file"),
                             (bpy.ops.flametomo.keep_results, {}, "output folder")):
            text = _refusal(op, **kw)
            assert "Reconstruct is running" in text and uses in text, text
        assert reconstruct.FLAMETOMO_OT_cancel_job.poll(bpy.context)
        assert len(scene.objects) and not results.result_objects(scene, "RESULT")
    finally:
        gate.set()
    assert job.wait(120)
    reports = job.finish(bpy.context)
    assert job.state == "done", reports
    (vol,) = results.result_objects(scene, "RESULT")
    assert vol.name == "Flame" and results.result_file(vol) == job.vdb_path.resolve()
    assert any("reconstruction finished" in text for _, text in reports)
    assert jobs.running() is None and bpy.ops.flametomo.simulate.poll()
    assert bpy.ops.flametomo.load_sample_scene.poll() and bpy.ops.flametomo.preview.poll()


def test_a_result_is_not_loaded_into_a_replaced_setup(fresh, quick):
    """The file is replaced while Reconstruct runs (a new file, then the sample loaded again:
    the same scene name, another set-up): the result is not loaded, one report says so, the
    files on disk stay.  A job whose scene is another one of the same file brings its result
    into that scene, not the one shown."""
    bpy = fresh
    quick()
    from flame_tomography.addon import jobs, results
    from flame_tomography.addon.operators import reconstruct
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    job = reconstruct.ReconstructJob.from_blender(bpy.context.scene)
    gate = _held(job)
    job.start()
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    gate.set()
    assert job.wait(120)
    assert bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem) == {"FINISHED"}
    scene = bpy.context.scene
    assert scene.name == job.setup[0]
    reports = job.finish(bpy.context)
    assert job.state == "discarded"
    assert not [text for level, text in reports if level == "ERROR"], reports
    (line,) = [text for level, text in reports if "not loaded" in text]
    assert "not loaded" in line and "replaced or closed" in line and "files stay" in line, line
    assert not results.result_objects(scene, "RESULT") and job.vdb_path.is_file()
    assert jobs.active() is None

    # the job's scene is not the one shown: its result goes to its own scene
    from blender_helpers import quick_setup
    quick_setup(bpy, scene.flametomo.backend)
    assert bpy.ops.flametomo.simulate() == {"FINISHED"}
    job = reconstruct.ReconstructJob.from_blender(scene)
    other = bpy.data.scenes.new("Other")
    job.run()
    reports = job.finish(SimpleNamespace(scene=other))
    assert job.state == "done", reports
    assert results.result_objects(scene, "RESULT") and not results.result_objects(other, "RESULT")

    # a scene renamed while its job ran is still its set-up
    job = reconstruct.ReconstructJob.from_blender(scene)
    job.run()
    scene.name = "Renamed"
    reports = job.finish(SimpleNamespace(scene=other))
    assert job.state == "done", reports


def test_progress_time_left_from_measured_steps_and_totals_never_go_down(bpy):
    """``jobs.estimate`` with a fake clock: the set-up before the first step does not count
    (a reconstruction that took 100 s to build its models and then 1 s per iteration has
    about 27 s left at 3/30, not 900), the estimate counts down during a step but not below
    the steps not begun, totals only grow, unequal known costs weigh the time left, and a
    phase whose later steps cost more gives a lower bound."""
    from flame_tomography.addon import jobs
    from flame_tomography.addon.operators import design
    from flame_tomography.backend.scene.scene import Scene

    def hist(*steps, total=30, start=0.0, phase="", exact=True):
        return [(start, 0, total, None, True)] + [(t, i + 1, total, phase, exact) for i, t in enumerate(steps)]

    assert jobs.estimate(hist(100.0), 100.0)["eta"] is None               # one step: not timed yet
    h = hist(100.0, 101.0, 102.0)
    e = jobs.estimate(h, 102.0)
    assert e["total"] == 30 and e["done"] == 3 and e["eta"] == pytest.approx(27.0) and not e["at_least"]
    assert jobs.estimate(h, 102.5)["eta"] == pytest.approx(26.5)          # counts down in a step
    assert jobs.estimate(h, 110.0)["eta"] == pytest.approx(26.0)          # not below 26 steps
    assert jobs.estimate(h + [(103.0, 30, 30, "", True)], 103.0)["eta"] == 0.0

    # totals: said once, kept or raised, never taken back
    h = [(0.0, 0, 27, None, True), (1.0, 1, 27, "a", True), (2.0, 2, 45, "a", True), (3.0, 3, 40, "a", True)]
    assert jobs.estimate(h, 3.0)["total"] == 45

    # known unequal costs (a plenoptic camera four times a single-lens one): the time per unit
    # of cost after the first step
    h = [(0.0, 0, 3, None, True), (10.0, 1, 3, "", True), (12.0, 2, 3, "", True)]
    assert jobs.estimate(h, 12.0, weights=[1, 2, 4])["eta"] == pytest.approx(4.0)

    # phases: the mean of the current phase's steps; a lower bound while dearer steps are to come
    h = [(0.0, 0, 10, None, True), (5.0, 1, 10, "cheap", False), (6.0, 2, 10, "cheap", False),
         (7.0, 3, 10, "cheap", False)]
    e = jobs.estimate(h, 7.0)
    assert e["at_least"] and e["eta"] == pytest.approx(7.0)
    h += [(17.0, 4, 12, "dear", True), (27.0, 5, 12, "dear", True)]
    e = jobs.estimate(h, 27.0)
    assert not e["at_least"] and e["total"] == 12 and e["eta"] == pytest.approx(70.0)

    # Evaluate Set-up: the footprints are the steps known at the start; the total grows by the
    # solves when the backend knows them, never down; a lower bound until then
    job = design.EvaluateJob(Scene.load(SMALL3), "/nonexistent", points=8)
    job._mark_started()
    totals = []
    for i in range(8):
        job.progress.step(f"footprint {i + 1}/8")
        totals.append(job.status()["total"])
        assert job.status()["at_least"]
    job.progress.total = 8 + 2 * 3
    for g in range(3):
        job.progress.step(f"responses {g + 1}/3")
        totals.append(job.status()["total"])
        job.progress.step(f"noise {g + 1}/3")
        totals.append(job.status()["total"])
    assert totals == sorted(totals) and totals[0] == 8 and totals[-1] == 14
    assert not job.status()["at_least"] and job.status()["fraction"] == 1.0
    job.state = "running"
    assert job.text().startswith("Evaluate 14/14, noise 3/3")


def _orphans(bpy):
    return sorted(f"{kind}:{d.name}" for kind in ("materials", "meshes", "images", "volumes", "cameras",
                                                     "objects", "node_groups", "textures")
                  for d in getattr(bpy.data, kind) if d.users == 0)


def test_two_simulates_and_reconstructs_leave_no_orphans(fresh, quick):
    """A second Simulate and Reconstruct replace the first's images, Volume, material and
    isosurfaces: no data block is left without users, and the names stay the same."""
    bpy, scene = fresh, quick()
    names = []
    for _ in range(2):
        assert bpy.ops.flametomo.simulate() == {"FINISHED"}
        assert bpy.ops.flametomo.reconstruct() == {"FINISHED"}
        assert _orphans(bpy) == []
        names.append(sorted(m.name for m in bpy.data.materials))
    assert names[0] == names[1] and "Flame emission" in names[1]
    scene.flametomo.iso_fractions = (0.02, 0.0, 0.7)          # one isosurface removed
    assert _orphans(bpy) == []


def test_loading_the_sample_into_the_general_template_hides_the_cube(bpy, tmp_path):
    """The General template's 2 m cube encloses the sample set-up: Load Sample Scene hides it
    (viewport and render) and says so in one line; the hidden cube and the set-up survive
    save and reopen."""
    from flame_tomography.addon import sync
    from flame_tomography.addon.operators import scene as scene_operators
    bpy.ops.wm.read_homefile(use_factory_startup=True)
    scene = bpy.context.scene
    cube = scene.objects["Cube"]
    assert not cube.hide_render and not cube.hide_viewport
    reports = []
    op = SimpleNamespace(report=lambda level, text: reports.append((level, text)))
    assert scene_operators._load(op, bpy.context, SMALL3, sample=True) == {"FINISHED"}
    assert cube.hide_render and cube.hide_viewport
    (line,) = [text for _, text in reports if "Cube" in text]
    assert "hid the default 'Cube'" in line

    bpy.ops.wm.read_homefile(use_factory_startup=True)              # the operator, as a user runs it
    assert bpy.ops.flametomo.load_sample_scene(name=SMALL3.stem) == {"FINISHED"}
    scene = bpy.context.scene
    cube = scene.objects["Cube"]
    assert cube.hide_render and cube.hide_viewport
    assert not scene.objects["Light"].hide_render                   # only the cube
    cams = [ob.name for ob in sync.camera_objects(scene)]
    path = tmp_path / "general.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(path)) == {"FINISHED"}
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    assert scene.objects["Cube"].hide_render and scene.objects["Cube"].hide_viewport
    assert [ob.name for ob in sync.camera_objects(scene)] == cams and sync.volume_object(scene) is not None
    assert scene_operators.default_cube(scene) is None                          # loading again says nothing more
