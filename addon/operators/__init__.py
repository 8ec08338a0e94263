"""The add-on's operators, one module per area; the classes are registered by the list in
``addon/__init__.py``.

* ``job_operator``: ``JobOperator`` (runs a job: synchronously from scripts, in the
  background from the UI, Esc cancels) and ``Locked`` (refused while a job runs).
* ``scene``: add cameras and the volume, sample scenes, import/export scene files, sync,
  render through a camera.
* ``reconstruct``: simulate, import and view images, reconstruct, cancel, keep results,
  check OpenCL.
* ``sequence``: reconstruct a sequence of frames, load a reconstructed sequence.
* ``preview``: the quick preview of the cameras' images.
* ``calibrate``: the cameras' poses from a target, a plenoptic camera's array from a white image.
* ``design``: evaluate a set-up, optimize the cameras' placement.
"""
