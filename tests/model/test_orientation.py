"""Image orientation by hand (docs/model.md "Images", "Microlens arrays"): what the model writes is
the upright picture seen through the camera, and each plenoptic microimage is turned as the
optics say.  No second renderer exists for the plenoptic camera, so the expectations are
computed here from the thin-lens geometry alone.

A point up and to the camera's right (``x_c > 0``, ``y_c > 0``) is imaged through the main
lens centre to ``(s, t) = -(x_c, y_c) · D / d``: down and to the left on the detector, which
the upright image shows at the top right (columns along ``-s``, rows along ``+t``).

Plenoptic 2.0: the main lens forms an intermediate image ``P'`` a distance ``b`` behind
(``b > 0``, a virtual object for the lenslets) or in front of (``b < 0``, a real one) the
microlens array.  The chief ray from ``P'`` through the centre ``c`` of a lenslet meets the
detector ``D_μd`` behind the array at ``c + (P' - c) · D_μd / b``: for ``b > 0`` the copy of
the point lies from the lenslet's centre toward ``P'`` and follows it (an erect microimage
of the already inverted intermediate image: upright in the file like the whole picture);
for ``b < 0`` it lies away from ``P'`` and moves against it (each microimage rotated by 180°
against the picture).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scenes

from flame_tomography.backend import Scene
from flame_tomography.backend.simulate import image_volume

VOXEL = 0.1
N = 61                          # the volume: 61 × 61 × 3 voxels of 0.1 mm, centred on the origin


def _point_volume(right_mm: float, up_mm: float, half: int = 0) -> np.ndarray:
    """A cube of (2·half + 1)² voxels centred ``right_mm`` to the camera's right and ``up_mm``
    up.  The cameras below sit on -z looking at +z with up +y, so camera right is world -x
    (right = forward × up)."""
    x = np.zeros((N, N, 3))
    i, j = N // 2 - round(right_mm / VOXEL), N // 2 + round(up_mm / VOXEL)
    x[i - half:i + half + 1, j - half:j + half + 1, 1] = 1.0
    return x


def _scene(camera: dict) -> Scene:
    return Scene.from_dict({"volume": {"shape": [N, N, 3], "voxel_size": [VOXEL] * 3, "center": [0.0, 0.0, 0.0]},
                            "camera": [camera]})


def _image(scene: Scene, x: np.ndarray, backend: str) -> np.ndarray:
    return image_volume(scene, x.astype(np.float32), scene.volume, backend=backend)[0][scene.camera_names[0]]


def _centroid(y, mask=None):
    w = y if mask is None else y * mask
    r, c = np.indices(y.shape)
    return float((r * w).sum() / w.sum()), float((c * w).sum() / w.sum())


def _file_position(s, t, rows, cols, pitch):
    """(row, col) of detector point (s, t) in the upright image (docs/model.md "Images")."""
    return (rows - 1) / 2 + t / pitch, (cols - 1) / 2 - s / pitch


# -- single lens -------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_single_lens_point_up_right_lands_top_right(backend):
    cam = scenes.single_lens("c", pixels=64, pitch=0.01, k=4)
    cam["detector"]["pixels"] = [64, 48]                       # not square: rows and columns differ
    sc = _scene(cam)
    d = -cam["position"][2]                                     # the volume's centre is in focus
    D, pitch = cam["detector"]["distance"], cam["detector"]["pitch"]
    right, up = 2.0, 1.2
    y = _image(sc, _point_volume(right, up, half=2), backend)
    r, c = _centroid(y)
    # chief ray through the lens centre: (s, t) = -(right, up) D/d; in the file: top right
    r_exp, c_exp = _file_position(-right * D / d, -up * D / d, 48, 64, pitch)
    assert r_exp < (48 - 1) / 2 - 4 and c_exp > (64 - 1) / 2 + 7
    assert r == pytest.approx(r_exp, abs=0.1) and c == pytest.approx(c_exp, abs=0.1)
    assert np.unravel_index(np.argmax(y), y.shape) == (round(r_exp), round(c_exp))


# -- plenoptic ---------------------------------------------------------------------------------

GALILEAN = dict(distance_from_lens=112.0, distance_to_detector=2.2, focal_length=3.0)     # the sample optics
KEPLERIAN = dict(distance_from_lens=130.0, distance_to_detector=2.0, focal_length=1.66)   # array behind P'


def _plenoptic(optics) -> dict:
    cam = scenes.plenoptic("p", pixels=72, pitch=0.02, k=8, focal_lengths=(optics["focal_length"],))
    cam["microlens_array"].update(distance_from_lens=optics["distance_from_lens"],
                                  distance_to_detector=optics["distance_to_detector"])
    return cam


def _microimages(cam, rows, cols):
    """File (row, col) of every microimage centre on the detector, and their spacing in pixels:
    lenslet centres of the hex lattice projected through the main-lens centre."""
    mla, pitch = cam["microlens_array"], cam["detector"]["pitch"]
    p = 2 * mla["radius"]
    grow = (mla["distance_from_lens"] + mla["distance_to_detector"]) / mla["distance_from_lens"]
    a, b = np.meshgrid(np.arange(-12, 13), np.arange(-12, 13), indexing="ij")
    s, t = p * (a + b / 2) * grow, p * b * math.sqrt(3) / 2 * grow
    r, c = _file_position(s.ravel(), t.ravel(), rows, cols, pitch)
    inside = (r > 2) & (r < rows - 3) & (c > 2) & (c < cols - 3)
    return np.stack([r[inside], c[inside]], axis=1), p * grow / pitch


def _copies(y, centres, spacing):
    """{microimage index: (row, col) centroid of the light inside it} for the lit microimages."""
    rr, cc = np.indices(y.shape)
    out, sums = {}, {}
    for i, (r0, c0) in enumerate(centres):
        mask = (rr - r0) ** 2 + (cc - c0) ** 2 <= (0.45 * spacing) ** 2
        sums[i] = float((y * mask).sum())
        if sums[i] > 0:
            out[i] = _centroid(y, mask)
    top = max(sums.values())
    return {i: rc for i, rc in out.items() if sums[i] > 0.1 * top}


@pytest.mark.parametrize("optics,virtual", [(GALILEAN, True), (KEPLERIAN, False)], ids=["galilean", "keplerian"])
def test_plenoptic_point_up_right_and_microimage_turn(optics, virtual):
    cam = _plenoptic(optics)
    sc = _scene(cam)
    rows = cols = 72
    pitch, R = cam["detector"]["pitch"], cam["lens"]["radius"]
    d, f = -cam["position"][2], cam["lens"]["focal_length"]
    d_mu, d_md = optics["distance_from_lens"], optics["distance_to_detector"]
    z_i = 1 / (1 / f - 1 / d)                                   # the main lens's image of the point
    b = z_i - d_mu                                              # ... behind the array (> 0) or in front
    assert (b > 0) == virtual
    right, up, dup = 1.6, 1.2, 0.6
    y = _image(sc, _point_volume(right, up, half=3), "opencl")
    # the whole picture: the point's place is where its chief ray through the lens centre lands
    place = np.array(_file_position(-right * (d_mu + d_md) / d, -up * (d_mu + d_md) / d, rows, cols, pitch))
    r, c = _centroid(y)
    assert r < (rows - 1) / 2 and c > (cols - 1) / 2           # the top right quadrant
    assert np.hypot(r - place[0], c - place[1]) < 2.0, (r, c, place)
    # each microimage: its copy lies from the microimage's centre toward the point's place
    # (b > 0) or away from it (b < 0): offset = to_place · D_μd z_i / (b (D_μm + D_μd))
    k = d_md * z_i / (b * (d_mu + d_md))
    radius = R * d_md / d_mu / pitch                            # of a microimage, pixels
    centres, spacing = _microimages(cam, rows, cols)
    copies = _copies(y, centres, spacing)
    checked = 0
    for i, rc in copies.items():
        to_place = place - centres[i]
        if not 0.2 * radius < abs(k) * np.hypot(*to_place) < 0.85 * radius:
            continue                        # too near the centre for a direction, or cut by the rim
        offset = np.asarray(rc) - centres[i]
        np.testing.assert_allclose(offset, k * to_place, atol=0.3, err_msg=f"microimage {i}")
        checked += 1
    assert checked >= 6, checked
    # moving the point up moves every copy up in the file (upright microimages) or down
    # (inverted): by ΔP'·D_μd/b with ΔP' = -Δup·z_i/d along t, rows along +t
    moved = _copies(_image(sc, _point_volume(right, up + dup, half=3), "opencl"), centres, spacing)
    both = [i for i in sorted(set(copies) & set(moved))
            if abs(k) * np.hypot(*(place - centres[i])) < 0.5 * radius]
    assert len(both) >= 2, both
    drow = np.array([moved[i][0] - copies[i][0] for i in both])
    dcol = np.array([moved[i][1] - copies[i][1] for i in both])
    expected = -dup * z_i / d * d_md / b / pitch
    assert np.all(np.sign(drow) == (-1.0 if virtual else 1.0)), drow
    np.testing.assert_allclose(drow, expected, atol=0.3)
    np.testing.assert_allclose(dcol, 0.0, atol=0.3)
