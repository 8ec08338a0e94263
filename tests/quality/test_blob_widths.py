"""The resolution a reconstruction delivers, from images the project's model did not make:
three Gaussian blobs (σ = one voxel) on a dim flame, imaged by the Monte Carlo tracer at twice
the grid's resolution, gains unknown, shot noise and read noise of 0.5 % of each camera's
maximum (negative pixels), reconstructed with the defaults (``recon_data.make_blob_data``).

A camera added must not blur what the others resolve: the head-on plenoptic camera sees
depth hardly at all, and with the side cameras' images it must leave each blob's depth
width about as the side cameras alone give it.  Measured (docs/reconstruction.md §2b): with
the default β the depth widths of the three cameras are 1.00–1.10 times the side cameras'
(1.00 at β = 0.3; with β sized by the cameras' summed curvature, 1.05–1.28), the rest the
smoothing prior's pull into the depth that the head-on camera leaves free.  The depth width
of two views 65° apart is bounded by their missing cone (the visual hull of a ball seen from
two directions ±32.5° off the depth axis is 1/sin 32.5° = 1.86 times as deep as wide): the
reconstructed blobs are 1.80–1.87 times as deep as wide, at that bound."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import recon_data as rd

from flame_tomography.backend.scene.scene import Scene
from flame_tomography.backend.solver import reconstruct

_OK, _WHY = rd.opencl_available()
pytestmark = pytest.mark.skipif(not _OK, reason=_WHY)

#: the three cameras' depth width over the side cameras' at most (measured 1.10 on 24³)
DEPTH_RATIO = 1.12
#: the depth of a two-view visual hull over its width, views ±32.5° off the depth axis
HULL_DEPTH_RATIO = 1.0 / np.sin(np.radians(32.5))


def widths_with(rec, cameras) -> np.ndarray:
    d = copy.deepcopy(rec.scene)
    d["camera"] = [c for c in d["camera"] if c["name"] in cameras]
    result = reconstruct(Scene.from_dict(d), {c: rec.images[c] for c in cameras})
    return rd.blob_widths(result.volume, rec.setup)


@pytest.fixture(scope="module")
def blob_recording(render_cache):
    return rd.make_blob_data(rd.SMALL, render_cache)


def test_an_added_camera_keeps_the_depth_the_side_cameras_resolve(blob_recording):
    """(On 40³ the same three cameras give depth ratios of 1.25 and blobs 2.0 times as deep as
    wide: docs/reconstruction.md §2b.)"""
    rec = blob_recording
    truth = rd.blob_widths(rec.truth, rec.setup)
    sides = widths_with(rec, ["left", "right"])
    every = widths_with(rec, ["plenoptic", "left", "right"])
    print(f"\nblob FWHM (voxels, x y z per blob): truth {truth.round(2).tolist()}\n"
          f"  side cameras {sides.round(2).tolist()}\n  all three {every.round(2).tolist()}")
    # depth: about as the side cameras alone give it
    assert np.all(every[:, 2] <= DEPTH_RATIO * sides[:, 2]), (every[:, 2] / sides[:, 2])
    # across: as the truth's (the side cameras alone come out sharper than the truth: ringing)
    assert np.all(np.abs(every[:, :2] / truth[:, :2] - 1) <= 0.12), (every[:, :2] / truth[:, :2])
    # depth against width: at the two views' visual hull (measured 1.80–1.87), what sets it
    across = every[:, :2].mean(axis=1)
    assert np.all(every[:, 2] <= 1.05 * HULL_DEPTH_RATIO * across), (every[:, 2] / across)
