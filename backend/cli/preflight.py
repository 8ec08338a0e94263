"""What the verbs refuse about a scene and the files it names, checked before any model is
built; ``check`` runs the same function, so that it refuses whatever a verb would and the
two cannot drift apart.  Here, above every package it reads (scene, measurements, sequence).

* ``[reconstruction] support`` a file: a regular, readable volume of the grid's shape with
  a voxel > 0 (``support.file_support``); one that keeps very few voxels is a warning
  (``support.few_voxels``);
* ``[camera.measurement].weights``: regular, readable files of the camera's size, finite
  and >= 0 (``measurements.weight_files``); ``dark`` and ``white``: regular files;
* ``[reconstruction] subsets``: every ordered subset of every camera holds an open angular
  cell (the solver's ``CameraOperator.ordered_subsets`` refuses it after the models are
  built: minutes on a large camera);
* with ``images``: the images (``measurements.load_measurements``: readable, of the
  camera's size, not all zero or saturated, a possible ``bit_depth``); the verbs read them
  anyway, ``check`` reads the ones the scene names that exist (one not there yet is a
  warning: ``simulate`` writes it) or those of ``--images``;
* with ``sequence``: the ``[sequence]`` frames that ``reconstruct-sequence`` would find.
"""
from __future__ import annotations

import warnings

import numpy as np

from ..scene.scene import Scene, SceneError


def check_subsets(scene: Scene) -> None:
    """``[reconstruction] subsets`` against each camera's angular cells: a subset without an
    open cell is an error naming the camera and the largest number that works."""
    n = scene.reconstruction.subsets
    if n <= 1:
        return
    for cam in scene.cameras:
        weights = np.asarray(cam.angular_grid.weights, np.float64)
        if _subsets_work(weights, n):
            continue
        cells = int(np.count_nonzero(weights > 0))
        best = next(k for k in range(min(n - 1, cells), 0, -1) if _subsets_work(weights, k))
        raise SceneError(f"reconstruction.subsets = {n}: camera {cam.name!r} has {cells} open angular cells "
                         f"(model.angular_samples {list(cam.model.angular_samples)}), so some ordered subsets "
                         f"would hold none; use subsets <= {best}, or more angular_samples")


def _subsets_work(weights: np.ndarray, n: int) -> bool:
    """Every one of the ``n`` ordered subsets (``lightfield.spread_subsets``, as the solver
    makes them) holds some aperture weight."""
    from ..model.lightfield import spread_subsets
    return all(float(np.sum(weights * cells)) > 0 for cells in spread_subsets(weights, n))


def check_sequence(scene: Scene) -> None:
    """The ``[sequence]`` frames: some frame has an image for every camera (what
    ``reconstruct-sequence`` refuses before it starts a cluster)."""
    from ..sequence.frames import check_sequence as check_frames
    check_frames(scene)


def check_before_work(scene: Scene, images: bool = False, images_dir=None, sequence: bool = False) -> list[str]:
    """Raise (``SceneError``: one line naming the key or file and the fix) what a verb would
    refuse about ``scene`` and its files (module doc); return the warnings they give (a
    verb reports those itself as it meets them, ``check`` prints them)."""
    from ..measurements.images import load_measurements
    from ..measurements.raw import raw_frame_files
    from ..measurements.support import few_voxels, file_support
    from ..measurements.weights import weight_files
    from ..scene.key_types import SUPPORT_WORDS
    found: list[str] = []
    value = scene.reconstruction.support
    if value not in SUPPORT_WORDS:
        w = few_voxels(file_support(scene, value), f"reconstruction.support = {value!r}")
        found += [w] if w else []
    check_subsets(scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        weight_files(scene, scene.camera_names)
        raw_frame_files(scene, scene.camera_names)
        if images:
            image = {n: m.image for n in scene.camera_names if (m := scene.measurements.get(n)) is not None and m.image}
            named = list(image)
            absent = [n for n in named if not scene.resolve(image[n]).exists()]
            if absent:       # not refused: `simulate` writes them; `reconstruct` refuses them by name
                warnings.warn(f"the images of {', '.join(map(repr, absent))} do not exist yet (simulate writes "
                              f"them; reconstruct needs them)", stacklevel=2)
                named = [n for n in named if n not in absent]
            if images_dir is not None or named:
                load_measurements(scene, images_dir, cameras=None if images_dir is not None else named)
    found += [str(w.message) for w in caught]
    if sequence:
        check_sequence(scene)
    return found
