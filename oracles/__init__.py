"""Independent oracles: images the project's camera model did not make, for the tests, the
demo and the studies to compare it with.

    mc_tracer.py      Monte Carlo ray tracer of continuous rays through the voxel boxes
                      (imports nothing from the project)
    raw_camera.py     synthetic raw plenoptic camera: the tracer's images through a raw sensor
                      model, written as a camera writes its files (imports only the tracer)
    cycles_render.py  Blender's Cycles renders of a single-lens camera, in the model's units
                      (drives Blender through the add-on)

Nothing in ``backend/`` or ``addon/`` imports them, and the Blender extension zip leaves
this folder out.
"""
