"""The microimage lattice of a plenoptic camera's white image (``microlens`` module doc): the
lattice's geometry on the sensor, finding and measuring the microimages, and the
least-squares fit of the lattice to their centres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.cameras import PlenopticCamera
from ..scene.scene import SceneError

#: at least this many microimages must be found, and this fraction of them on the lattice
MIN_MICROIMAGES = 20
MIN_ON_LATTICE = 0.6
#: the lattice's angular order (|mean exp(i·order·φ)| of the neighbour directions) below
#: which no lattice is visible
MIN_ORDER = 0.5
SQRT3 = math.sqrt(3.0)


class MicrolensCalibrationError(SceneError):
    """A white (or target) image that cannot calibrate the array; the message says why."""


# -- the lattice ------------------------------------------------------------------------------

def lattice_basis(pattern: str) -> np.ndarray:
    """(2, 2): the unit lattice's vectors of indices a and b as columns (docs/model.md "Microlens arrays")."""
    return np.array([[1.0, 0.5], [0.0, SQRT3 / 2]]) if pattern == "hex" else np.eye(2)


def site_type(pattern: str, ab: np.ndarray, n: int) -> np.ndarray:
    """The focal-length index of lattice sites ``ab`` (N, 2)."""
    ab = np.asarray(ab)
    return ((ab[:, 0] - ab[:, 1]) if pattern == "hex" else (ab[:, 0] + ab[:, 1])) % n


def rotation_2d(theta: float) -> np.ndarray:
    """The 2-D rotation by ``theta`` (radians)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def lattice_points(params, ab: np.ndarray, pattern: str) -> np.ndarray:
    """(N, 2) (s, t) of lattice sites ``ab`` for ``params = (T_s, T_t, spacing, rotation rad)``."""
    ts, tt, sp, th = params
    return np.array([ts, tt]) + sp * (rotation_2d(th) @ lattice_basis(pattern) @ np.asarray(ab, float).T).T


def pixels_to_st(rc: np.ndarray, cam) -> np.ndarray:
    """Upright (row, col) pixel positions → detector (s, t) mm from the sensor's centre (docs/model.md "Images")."""
    rows, cols = cam.image_shape
    rc = np.asarray(rc, float)
    return np.column_stack([((cols - 1) / 2 - rc[:, 1]) * cam.pitch, (rc[:, 0] - (rows - 1) / 2) * cam.pitch])


def st_to_pixels(st: np.ndarray, cam) -> np.ndarray:
    """Detector (s, t) mm → upright (row, col) pixel positions (``pixels_to_st``'s inverse)."""
    rows, cols = cam.image_shape
    st = np.asarray(st, float)
    return np.column_stack([(rows - 1) / 2 + st[:, 1] / cam.pitch, (cols - 1) / 2 - st[:, 0] / cam.pitch])


def magnification(cam: PlenopticCamera) -> float:
    """``k = (D_μm + D_μd) / D_μm``: lenslet centres to microimage centres."""
    m = cam.microlens_array
    return (m.distance_from_lens + m.distance_to_detector) / m.distance_from_lens


def microimage_radius(cam: PlenopticCamera) -> float:
    """Radius (mm) of the largest microimage: the lenslet disk's image blurred by the main lens's."""
    m = cam.microlens_array
    dm, dd = m.distance_from_lens, m.distance_to_detector
    return max(m.radius * abs(1 + dd / dm - dd / f) for f in m.focal_lengths) + cam.lens_radius * dd / dm


# -- finding microimages ------------------------------------------------------------------------

def find_peaks(image: np.ndarray, spacing_px: float) -> np.ndarray:
    """(N, 2) integer (row, col) of the local maxima of ``image`` smoothed at a quarter of the
    microimage spacing: one per bright microimage."""
    from scipy import ndimage
    smooth = ndimage.gaussian_filter(image, max(0.2 * spacing_px, 0.7))
    size = max(3, int(round(0.7 * spacing_px)) | 1)
    peak = (smooth == ndimage.maximum_filter(smooth, size=size))
    low = ndimage.minimum_filter(smooth, size=int(round(1.5 * spacing_px)) | 1)
    contrast = smooth - low
    strong = contrast > 0.25 * float(np.percentile(contrast[peak], 90)) if peak.any() else peak
    edge = 1
    peak[:edge], peak[-edge:], peak[:, :edge], peak[:, -edge:] = False, False, False, False
    return np.argwhere(peak & strong)


def rough_lattice(points: np.ndarray, pattern: str, spacing: float, rotation: float):
    """(spacing, rotation rad, order, fraction on the lattice) from the neighbour vectors of
    ``points`` (N, 2) (s, t), near the nominal ``spacing`` and nearest the nominal
    ``rotation`` (the lattice's symmetry leaves it defined modulo 60° or 90°)."""
    from scipy.spatial import cKDTree
    order = 6 if pattern == "hex" else 4
    dist, idx = cKDTree(points).query(points, k=min(len(points), order + 1))
    vec = points[idx[:, 1:]] - points[:, None, :]
    length = dist[:, 1:]
    near = (length > 0.6 * spacing) & (length < 1.4 * spacing)
    if near.sum() < order:
        return None
    phi = np.arctan2(vec[..., 1][near], vec[..., 0][near])
    z = np.mean(np.exp(1j * order * phi))
    base = float(np.angle(z)) / order
    period = 2 * math.pi / order
    rot = base + period * round((rotation - base) / period)
    on = float(np.mean(near.sum(axis=1) >= 2))
    return float(np.median(length[near])), rot, float(abs(z)), on


def index_sites(points: np.ndarray, params, pattern: str) -> tuple[np.ndarray, np.ndarray]:
    """Nearest lattice indices (N, 2) of ``points`` and their distance from the site, in spacings."""
    ts, tt, sp, th = params
    inv = np.linalg.inv(sp * rotation_2d(th) @ lattice_basis(pattern))
    u = (inv @ (np.asarray(points) - np.array([ts, tt])).T).T
    ab = np.round(u).astype(np.int64)
    miss = np.linalg.norm((lattice_basis(pattern) @ (u - ab).T).T, axis=1)
    return ab, miss


def windows(shape, centres_rc: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2h+1, 2h+1) row and column indices of the pixels within ``half`` of each centre's
    nearest pixel, clipped to the image: ``img[r, q]`` are the microimages' patches."""
    rows, cols = shape
    dr, dc = np.mgrid[-half:half + 1, -half:half + 1]
    base = np.round(centres_rc).astype(np.int64)
    return (np.clip(base[:, 0, None, None] + dr[None], 0, rows - 1),
            np.clip(base[:, 1, None, None] + dc[None], 0, cols - 1))


def subpixel_centres(image: np.ndarray, guess_rc: np.ndarray, spacing_px: float, iterations: int = 12):
    """(N, 2) float (row, col): each microimage's centre, by a centroid weighted with a
    Gaussian (σ = a quarter of the spacing) re-centred on the result until it stays (the
    centre of a symmetric spot, whatever the pixel phase)."""
    h = int(math.ceil(0.65 * spacing_px))
    sig2 = (0.25 * spacing_px) ** 2
    c = np.array(guess_rc, float)
    for _ in range(iterations):
        r, q = windows(image.shape, c, h)
        v = image[r, q]
        yr, yc = r - c[:, 0, None, None], q - c[:, 1, None, None]
        g = v * np.exp(-(yr ** 2 + yc ** 2) / (2 * sig2))
        total = g.sum(axis=(1, 2))
        total = np.where(total > 0, total, 1.0)
        step = np.column_stack([(g * yr).sum(axis=(1, 2)), (g * yc).sum(axis=(1, 2))]) / total[:, None]
        c = c + step
        if np.max(np.abs(step)) < 1e-5:
            break
    return c


def microimage_flux(img: np.ndarray, centres_rc: np.ndarray, spacing_px: float) -> np.ndarray:
    """Each microimage's light: the mean of ``img`` about its centre weighted by a Gaussian of
    0.35 spacings (a smooth window: a hard-edged one would count more or fewer pixels as the
    centre moves between them)."""
    r, q = windows(img.shape, centres_rc, int(math.ceil(0.9 * spacing_px)))
    dist2 = (r - centres_rc[:, 0, None, None]) ** 2 + (q - centres_rc[:, 1, None, None]) ** 2
    g = np.exp(-dist2 / (2 * (0.35 * spacing_px) ** 2))
    return (img[r, q] * g).sum(axis=(1, 2)) / g.sum(axis=(1, 2))


# -- the lattice fit ---------------------------------------------------------------------------

@dataclass
class LatticeFit:
    """The microimage lattice on the sensor: ``params = (T_s, T_t, spacing, rotation)`` (mm,
    mm, mm, rad), their covariance, the sites used and the residuals (px)."""
    pattern: str
    params: np.ndarray
    cov: np.ndarray
    ab: np.ndarray
    residuals_px: np.ndarray          # (N,) distance of each used centre from its fitted site
    inliers: np.ndarray               # bool (N,)

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def fit_lattice(points: np.ndarray, ab: np.ndarray, pattern: str, x0, pitch_px: float) -> LatticeFit:
    """Least squares (soft-L1 loss) of ``lattice_points`` to ``points`` (N, 2 (s, t) mm)."""
    from scipy.optimize import least_squares
    points, ab = np.asarray(points, float), np.asarray(ab)
    if len(points) < MIN_MICROIMAGES:
        raise MicrolensCalibrationError(f"only {len(points)} usable microimages; at least {MIN_MICROIMAGES} needed")

    def resid(p):
        return (lattice_points(p, ab, pattern) - points).ravel()

    r0 = resid(np.asarray(x0, float))
    scale = max(1.4826 * float(np.median(np.abs(r0))), 1e-6)
    sol = least_squares(resid, np.asarray(x0, float), loss="soft_l1", f_scale=2 * scale, x_scale="jac")
    res = sol.fun.reshape(-1, 2)
    dist = np.linalg.norm(res, axis=1)
    spread = 1.4826 * float(np.median(np.abs(sol.fun)))
    inliers = dist < max(6 * spread, 1e-9)
    # covariance of the least-squares solution from the inliers (robust scale of the residuals)
    J = sol.jac.reshape(-1, 2, 4)[inliers].reshape(-1, 4)
    dof = max(2 * int(inliers.sum()) - 4, 1)
    s2 = float(np.sum(res[inliers] ** 2)) / dof
    cov = np.linalg.pinv(J.T @ J) * s2
    return LatticeFit(pattern, sol.x, cov, ab, dist / pitch_px, inliers)
