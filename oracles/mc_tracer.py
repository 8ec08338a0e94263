"""Independent Monte Carlo reference renderer for the camera models.

This module shares no code with the project (it imports nothing from
``flame_tomography``): it re-derives the geometry from the conventions in the
docs/model.md and traces continuous rays, so that agreement with the discretized
light-transport model means something.

What it computes, for each detector pixel ``i``::

    y_i = ∫_pixel ∫ L(s, t, u, v) du dv ds dt

with ``(u, v)`` the slopes of the ray *arriving at the detector* and ``L`` the
radiance carried by that ray, i.e. the exact line integral of the voxel volume
(piecewise constant, one box per voxel) along the scene part of the ray
(camera-frame ``z_c <= 0``, in front of the main lens), with Euclidean path
length.  Optics are paraxial ideal thin lenses::

    propagate by d:   s += d * u
    thin lens f, s0:  u -= (s - s0) / f

Estimators
----------
``render`` (backward tracing, the reference):

* single lens: sample a detector point ``s_d`` in the pixel and a point ``s_L``
  uniformly on the main-lens disk.  Behind the lens the ray has slope
  ``u' = (s_d - s_L) / D``; in front ``u = u' + s_L / f``.  At fixed ``s_d``,
  ``du' dv' = ds_L dt_L / D²``, so ``y = A_pix · πR²/D² · E[L]``.
* plenoptic: for every lenslet whose light can reach the pixel (its image on
  the detector is a disk of centre ``c (1 + D_μd/D_μm)`` and radius
  ``r |1 + D_μd/D_μm − D_μd/f_μ| + R D_μd/D_μm``), sample ``s_d`` in the pixel
  and ``s_m`` uniformly on the lenslet disk; ``u'' = (s_d − s_m)/D_μd``, undo
  the lenslet (``u' = u'' + (s_m − c)/f_μ``), propagate back to the main lens
  (``s_L = s_m − D_μm u'``), reject if ``|s_L| > R``, undo the main lens.  Each
  (pixel, lenslet) pair contributes ``A_pix · πr²/D_μd² · E[L · 1_hit]``.

Samples are stratified: per batch, a jittered ``m × m`` grid over the pixel
and an independent jittered ``m × m`` grid over the disk (concentric
square-to-disk map, area preserving), randomly paired.  Each pixel gets
``B`` independent batches (``B = 8`` unless ``samples_per_pixel`` is tiny); the
returned value is the mean of the batch estimates and the standard error is
their standard deviation over ``sqrt(B)``, which is an honest (unbiased
variance) estimate whatever the stratification gains.  The number of samples
actually used is ``B · m²`` with ``m = round(sqrt(samples_per_pixel / B))``
(per pixel for the single lens, per (pixel, lenslet) pair for plenoptic).

Lenslet ``(a, b)`` sits at ``detector.offset + microlens_array.offset +
R(rotation) · nominal(a, b)`` (docs/model.md "Microlens arrays"), and the pixels of a
sensor off the axis at ``detector.offset`` plus their place on the sensor.
``render(..., radiance=...)`` traces other sources than a volume (a white
diffuser filling the main lens, a textured plane), ``stop=`` adds a second
aperture behind the main lens (a lens barrel) that the project's model lacks.

``render_forward`` (forward tracing, an independent cross-check of the
geometry): samples scene-side rays at the main lens (``s_L`` on the disk,
slope ``u`` uniform in a box that covers every ray reaching the detector),
pushes them through the optics toward the detector and bins them.  Phase-space
volume is conserved by propagation and thin lenses (unit Jacobian), so
``y_i = πR² · |u-box| · E[L · 1(ray lands in pixel i)]``.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "camera_frame",
    "volume_geometry",
    "line_integrals",
    "camera_ray_radiance",
    "lenslet_centres",
    "uniform_radiance",
    "plane_radiance",
    "render",
    "render_forward",
    "nsd",
    "noise_floor",
]

# Elements (rays × plane crossings) processed at once by the line integrator.
_ELEMS_PER_CHUNK = 200_000
# Rays generated at once by the renderers.
_RAYS_PER_CHUNK = 250_000


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------

def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"zero-length vector {v}")
    return v / n


def camera_frame(cam: dict) -> tuple[np.ndarray, np.ndarray]:
    """(position, R) with R's columns the camera axes (right, up, -forward) in world."""
    pos = np.asarray(cam["position"], dtype=np.float64)
    fwd = _unit(np.asarray(cam["look_at"], dtype=np.float64) - pos)
    right = _unit(np.cross(fwd, np.asarray(cam["up"], dtype=np.float64)))
    up = np.cross(right, fwd)
    return pos, np.column_stack([right, up, -fwd])


def volume_geometry(scene: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shape, voxel_size, lower corner of the voxel box)."""
    vol = scene["volume"]
    shape = np.asarray(vol["shape"], dtype=np.int64)
    vs = np.asarray(vol["voxel_size"], dtype=np.float64)
    centre = np.asarray(vol.get("center", [0.0, 0.0, 0.0]), dtype=np.float64)
    return shape, vs, centre - shape * vs / 2.0


def _find_camera(scene: dict, name: str) -> dict:
    for cam in scene["camera"]:
        if cam["name"] == name:
            return cam
    raise KeyError(f"no camera named {name!r}")


# --------------------------------------------------------------------------
# exact line integrals through the voxel boxes (Siddon)
# --------------------------------------------------------------------------

def line_integrals(origins, directions, volume, voxel_size, lower, lam_max=np.inf,
                   lam_min=-np.inf) -> np.ndarray:
    """∫ x(o + λ d) |d| dλ over λ in [lam_min, lam_max] for each ray.

    ``origins``, ``directions``: (N, 3) world coordinates (directions need not
    be unit vectors; the |d| factor makes the result a Euclidean path
    integral).  ``volume`` (nx, ny, nz), boxes of ``voxel_size`` starting at
    ``lower``.  Every crossing with a voxel plane is found, the crossings are
    sorted, and each segment contributes its length times the value of the
    voxel containing its midpoint.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    x = np.ascontiguousarray(volume, dtype=np.float64)
    shape = np.asarray(x.shape, dtype=np.int64)
    vs = np.asarray(voxel_size, dtype=np.float64)
    lo = np.asarray(lower, dtype=np.float64)
    n_rays = o.shape[0]
    out = np.zeros(n_rays)
    lam_max = np.broadcast_to(np.asarray(lam_max, dtype=np.float64), (n_rays,))
    lam_min = np.broadcast_to(np.asarray(lam_min, dtype=np.float64), (n_rays,))
    flat = x.ravel()
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    planes = [lo[a] + np.arange(shape[a] + 1) * vs[a] for a in range(3)]
    n_cross = int(shape.sum() + 3)
    chunk = max(1, _ELEMS_PER_CHUNK // n_cross)
    for start in range(0, n_rays, chunk):
        sl = slice(start, min(n_rays, start + chunk))
        oc, dc = o[sl], d[sl]
        tmin = lam_min[sl].copy()
        tmax = lam_max[sl].copy()
        lams = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in range(3):
                da, pa = dc[:, a], oc[:, a]
                par = da != 0.0
                inv = np.where(par, 1.0 / np.where(par, da, 1.0), 0.0)
                t0 = (planes[a][0] - pa) * inv
                t1 = (planes[a][-1] - pa) * inv
                inside = (pa >= planes[a][0]) & (pa <= planes[a][-1])
                lo_a = np.where(par, np.minimum(t0, t1), np.where(inside, -np.inf, np.inf))
                hi_a = np.where(par, np.maximum(t0, t1), np.where(inside, np.inf, -np.inf))
                tmin = np.maximum(tmin, lo_a)
                tmax = np.minimum(tmax, hi_a)
                lam = (planes[a][None, :] - pa[:, None]) * inv[:, None]
                # rays parallel to these planes never cross them
                lam[~par] = -np.inf
                lams.append(lam)
        hit = tmax > tmin
        if not np.any(hit):
            continue
        idx = np.nonzero(hit)[0]
        tmin, tmax = tmin[idx], tmax[idx]
        L = np.concatenate([tmin[:, None]] + [lam[idx] for lam in lams] + [tmax[:, None]], axis=1)
        np.maximum(L, tmin[:, None], out=L)
        np.minimum(L, tmax[:, None], out=L)
        L.sort(axis=1)
        seg = L[:, 1:] - L[:, :-1]
        mid = L[:, 1:] + L[:, :-1]
        mid *= 0.5
        lin = np.zeros(mid.shape, dtype=np.int64)
        buf = np.empty(mid.shape)
        for a in range(3):
            np.multiply(mid, (dc[idx, a] / vs[a])[:, None], out=buf)
            buf += ((oc[idx, a] - lo[a]) / vs[a])[:, None]
            np.floor(buf, out=buf)
            np.clip(buf, 0, shape[a] - 1, out=buf)
            lin += buf.astype(np.int64) * strides[a]
        vals = flat[lin]
        out[start + idx] = np.einsum("ij,ij->i", seg, vals) * np.linalg.norm(dc[idx], axis=1)
    return out


def camera_ray_radiance(scene: dict, cam: dict, volume, s, t, u, v) -> np.ndarray:
    """Radiance of scene-side rays given at the main-lens plane in camera coordinates.

    The ray passes through ``(s, t, 0)`` with direction ``(u, v, 1)`` in the
    camera frame; only its part in front of the lens (``z_c <= 0``) emits.
    """
    pos, R = camera_frame(cam)
    s = np.ravel(s)
    t = np.ravel(t)
    u = np.ravel(u)
    v = np.ravel(v)
    origins = pos[None, :] + s[:, None] * R[:, 0] + t[:, None] * R[:, 1]
    dirs = u[:, None] * R[:, 0] + v[:, None] * R[:, 1] + R[:, 2][None, :]
    shape, vs, lo = volume_geometry(scene)
    if tuple(np.shape(volume)) != tuple(shape):
        raise ValueError(f"volume shape {np.shape(volume)} != scene shape {tuple(shape)}")
    return line_integrals(origins, dirs, volume, vs, lo, lam_max=0.0)


def uniform_radiance(value: float = 1.0):
    """A white source: radiance ``value`` on every ray that enters the main lens (a uniform
    diffuser filling its aperture), for ``render(..., radiance=...)``."""
    def radiance(s, t, u, v):
        return np.full(np.size(s), float(value))
    return radiance


def plane_radiance(distance: float, texture):
    """A flat target perpendicular to the optical axis ``distance`` mm in front of the main
    lens: a ray's radiance is ``texture(x, y)`` (camera-frame x right, y up, mm from the
    axis) where it leaves the plane, for ``render(..., radiance=...)``."""
    def radiance(s, t, u, v):
        # the ray through (s, t, 0) along (u, v, 1) crosses z_c = -distance at λ = -distance
        return np.asarray(texture(np.ravel(s) - distance * np.ravel(u), np.ravel(t) - distance * np.ravel(v)),
                          dtype=np.float64)
    return radiance


def _passes_stop(stop, sL, tL, u1, v1):
    """Rays leaving the main lens at (sL, tL) with slopes (u1, v1) that clear a second
    circular stop ``stop = (distance behind the lens, radius)`` centred on the axis (a lens
    barrel: the field-dependent vignetting of a real main lens); all when ``stop`` is None."""
    if stop is None:
        return np.ones(np.shape(sL), dtype=bool)
    z, rad = stop
    return (sL + z * u1) ** 2 + (tL + z * v1) ** 2 <= rad * rad


def _shape_open(occ: dict, x, y, image=None):
    """1 where the point (x, y) of an occluder's own frame is in its opening, else 0 (its
    image's value for an image)."""
    shape = occ.get("shape", "rectangle")
    if shape == "rectangle":
        w, h = occ["size"]
        return ((np.abs(x) <= w / 2) & (np.abs(y) <= h / 2)).astype(float)
    if shape == "disc":
        return (x * x + y * y <= occ["radius"] ** 2).astype(float)
    if shape == "slit":
        return (np.abs(x) <= occ["width"] / 2).astype(float)
    if shape == "holes":
        p, r = occ["pitch"], occ["radius"]
        i, j = np.round(x / p), np.round(y / p)
        inside = (x - i * p) ** 2 + (y - j * p) ** 2 <= r * r
        if "size" in occ:
            inside &= (np.abs(i * p) <= occ["size"][0] / 2) & (np.abs(j * p) <= occ["size"][1] / 2)
        return inside.astype(float)
    if shape == "image":
        rows, cols = image.shape
        w, h = occ["size"]
        col = np.floor((x + w / 2) / w * cols).astype(np.int64)
        row = np.floor((h / 2 - y) / h * rows).astype(np.int64)
        ok = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        return np.where(ok, image[np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1)], 0.0)
    raise ValueError(f"unknown occluder shape {shape!r}")


def _occluder_value(occ: dict, s, t, image=None):
    """Transmission of one ``[[camera.occluder]]`` table at camera-frame points (s, t) of its plane."""
    cs, ct = occ.get("center", (0.0, 0.0))
    a = math.radians(occ.get("rotation", 0.0))
    x = math.cos(a) * (s - cs) + math.sin(a) * (t - ct)
    y = -math.sin(a) * (s - cs) + math.cos(a) * (t - ct)
    open_ = _shape_open(occ, x, y, image)
    return 1.0 - open_ if occ.get("invert", False) else open_


def coded_mask_pattern(cam: dict) -> np.ndarray:
    """The random binary pattern of a coded-mask camera without a mask file: ``cells`` (cols,
    rows), each open with probability ``open_fraction``, from ``numpy.random.default_rng(seed)``."""
    m = cam["coded_mask"]
    cols, rows = m.get("cells", (32, 32))
    return (np.random.default_rng(m.get("seed", 0)).random((rows, cols)) < m.get("open_fraction", 0.5)).astype(float)


def _through_occluders(cam: dict, sL, tL, u1, v1, u, v):
    """Transmission of every occluder of a camera for rays leaving the main lens at (sL, tL)
    with slopes (u1, v1) behind it and (u, v) in front: a plane at distance ``d`` > 0 is
    crossed at ``(sL - d u, tL - d v)``, one at ``d`` < 0 (inside the camera, before a
    plenoptic camera's microlens array) at ``(sL + |d| u1, tL + |d| v1)``; a coded mask sits
    ``distance_to_detector`` in front of the sensor, centred on the sensor's centre, as large
    as the sensor."""
    out = np.ones(np.shape(sL))
    planes = [(o, None) for o in cam.get("occluder", [])]
    if cam.get("kind") == "coded_mask":
        m = cam["coded_mask"]
        cols, rows, pitch = _detector(cam)
        occ = {"shape": "image", "size": (cols * pitch, rows * pitch),
               "center": _detector_offset(cam),
               "distance": -(float(cam["detector"]["distance"]) - m["distance_to_detector"])}
        planes.append((occ, coded_mask_pattern(cam)))
    for occ, image in planes:
        d = float(occ["distance"])
        if d > 0:
            s, t = sL - d * u, tL - d * v
        else:
            s, t = sL - d * u1, tL - d * v1
        out *= _occluder_value(occ, s, t, image)
    return out


# --------------------------------------------------------------------------
# sampling helpers
# --------------------------------------------------------------------------

def _jittered(rng, prefix: tuple, m: int) -> np.ndarray:
    """(*prefix, m*m, 2) jittered-grid points in [0, 1)²."""
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    base = np.stack([i.ravel(), j.ravel()], axis=-1).astype(np.float64)
    return (base + rng.random(prefix + (m * m, 2))) / m


def _shuffle_last_but_one(rng, a: np.ndarray) -> np.ndarray:
    """Independently permute axis -2 of ``a`` for every leading index."""
    perm = np.argsort(rng.random(a.shape[:-1]), axis=-1)
    return np.take_along_axis(a, perm[..., None], axis=-2)


def _concentric_disk(p: np.ndarray) -> np.ndarray:
    """Shirley–Chiu area-preserving map of [0,1)² onto the unit disk."""
    a = 2.0 * p[..., 0] - 1.0
    b = 2.0 * p[..., 1] - 1.0
    use_a = np.abs(a) > np.abs(b)
    r = np.where(use_a, a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(use_a, (np.pi / 4) * (b / a), np.pi / 2 - (np.pi / 4) * (a / b))
    phi = np.where((a == 0) & (b == 0), 0.0, phi)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def _uniform_disk(rng, n: int) -> np.ndarray:
    return _concentric_disk(rng.random((n, 2)))


def _batch_layout(spp: int) -> tuple[int, int]:
    spp = int(spp)
    if spp < 2:
        raise ValueError("samples_per_pixel must be >= 2 (two batches give the error estimate)")
    n_batches = min(8, spp) if spp < 16 else 8
    m = max(1, int(round(math.sqrt(spp / n_batches))))
    return n_batches, m


def _pixel_centres(cols: int, rows: int, pitch: float):
    """Detector (s, t) of each pixel centre, rows × cols flattened.  Images are upright
    (docs/model.md "Images"): the lens inverts the scene, so a point up and to the right lands at
    s < 0, t < 0 on the detector and must appear at the top right of the array: columns
    run along -s, rows along +t."""
    s = ((cols - 1) / 2.0 - np.arange(cols)) * pitch
    t = (np.arange(rows) - (rows - 1) / 2.0) * pitch
    S, T = np.meshgrid(s, t)  # (rows, cols)
    return S.ravel(), T.ravel()


def _pixel_of(sd, td, cols: int, rows: int, pitch: float):
    """(row, col) of the pixels containing detector points (inverse of ``_pixel_centres``)."""
    return np.floor(td / pitch + rows / 2.0), np.floor(cols / 2.0 - sd / pitch)


# --------------------------------------------------------------------------
# microlens layout
# --------------------------------------------------------------------------

def _mla_params(cam: dict):
    mla = cam["microlens_array"]
    r = float(mla["radius"])
    pitch = float(mla.get("pitch", 2.0 * r))
    fls = [float(f) for f in mla["focal_lengths"]]
    pattern = mla.get("pattern", "hex")
    if pattern not in ("hex", "rect"):
        raise ValueError(f"unknown microlens pattern {pattern!r}")
    if pitch < 2.0 * r * (1 - 1e-12):
        raise ValueError("overlapping lenslet disks are not supported")
    return r, pitch, fls, pattern, float(mla["distance_from_lens"]), float(mla["distance_to_detector"])


def _lattice_frame(cam: dict):
    """(origin (2,), rotation matrix (2, 2)) of the lenslet lattice on the array plane, in
    optical-axis coordinates: lenslet (a, b) sits at ``origin + M @ nominal(a, b)``.  The
    array is fixed to the sensor: its ``offset`` is measured from the sensor's centre, which
    is ``detector.offset`` off the optical axis."""
    mla = cam["microlens_array"]
    th = math.radians(float(mla.get("rotation", 0.0)))
    M = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    origin = np.asarray(_detector_offset(cam)) + np.asarray(mla.get("offset", (0.0, 0.0)), dtype=np.float64)
    return origin, M


def _nominal(pattern: str, p: float, a, b):
    """Unrotated lattice point (s, t) of index (a, b)."""
    if pattern == "hex":
        return p * (a + b / 2.0), p * b * math.sqrt(3) / 2.0
    return p * a, p * b


def _focal_index(pattern: str, a, b, nf: int):
    return np.mod(a - b if pattern == "hex" else a + b, nf).astype(np.int64)


def lenslet_centres(cam: dict, half_extent: float, centre=(0.0, 0.0)):
    """Lenslet centres (M, 2) and focal lengths (M,) with |centre_μ - centre|_inf <= half_extent
    (optical-axis coordinates on the array plane)."""
    r, p, fls, pattern, _, _ = _mla_params(cam)
    origin, M = _lattice_frame(cam)
    # indices: a disc around the search square's centre, in the unrotated lattice frame
    q = M.T @ (np.asarray(centre, dtype=np.float64) - origin)
    reach = half_extent * math.sqrt(2.0) + 2 * p
    row = p * math.sqrt(3) / 2 if pattern == "hex" else p
    b = np.arange(math.floor((q[1] - reach) / row), math.ceil((q[1] + reach) / row) + 1)
    a_lo = math.floor((q[0] - reach) / p - (b.max() if pattern == "hex" else 0) / 2.0) - 1
    a_hi = math.ceil((q[0] + reach) / p - (b.min() if pattern == "hex" else 0) / 2.0) + 1
    a, b = np.meshgrid(np.arange(a_lo, a_hi + 1), b, indexing="ij")
    a, b = a.ravel(), b.ravel()
    c = np.stack(_nominal(pattern, p, a, b), axis=1).astype(np.float64) @ M.T + origin
    keep = np.all(np.abs(c - np.asarray(centre)) <= half_extent, axis=1)
    return c[keep], np.asarray(fls)[_focal_index(pattern, a, b, len(fls))[keep]]


def _nearest_lenslet(cam: dict, s: np.ndarray, t: np.ndarray):
    """For points on the array plane: (centre_s, centre_t, focal, inside-disk mask)."""
    r, p, fls, pattern, _, _ = _mla_params(cam)
    origin, M = _lattice_frame(cam)
    # into the lattice's own frame (M orthogonal: its inverse is its transpose)
    x, y = s - origin[0], t - origin[1]
    ls, lt = M[0, 0] * x + M[1, 0] * y, M[0, 1] * x + M[1, 1] * y
    if pattern == "hex":
        bf = lt / (p * math.sqrt(3) / 2)
        af = ls / p - bf / 2.0
    else:
        af, bf = ls / p, lt / p
    a0, b0 = np.floor(af), np.floor(bf)
    best = np.full(s.shape, np.inf)
    ba = np.zeros(s.shape)
    bb = np.zeros(s.shape)
    # the nearest lattice point of a point in a cell of the (a, b) basis is one of its corners
    for da in (0.0, 1.0):
        for db in (0.0, 1.0):
            a, b = a0 + da, b0 + db
            cs, ct = _nominal(pattern, p, a, b)
            d2 = (ls - cs) ** 2 + (lt - ct) ** 2
            better = d2 < best
            best = np.where(better, d2, best)
            ba = np.where(better, a, ba)
            bb = np.where(better, b, bb)
    ns, nt = _nominal(pattern, p, ba, bb)
    cs = origin[0] + M[0, 0] * ns + M[0, 1] * nt
    ct = origin[1] + M[1, 0] * ns + M[1, 1] * nt
    return cs, ct, np.asarray(fls)[_focal_index(pattern, ba, bb, len(fls))], best <= r * r


# --------------------------------------------------------------------------
# backward renderer
# --------------------------------------------------------------------------

def render(scene: dict, camera_name: str, volume, samples_per_pixel: int, seed: int, radiance=None,
           stop=None):
    """Monte Carlo image (rows, cols) and its standard error, both float64.

    ``samples_per_pixel`` is per pixel (single lens) or per (pixel, lenslet)
    pair that can carry light (plenoptic), rounded to ``B · m²`` (see the
    module docstring).  The result depends only on the arguments.
    ``radiance``: instead of the volume (then None), the radiance of scene-side
    rays at the main lens, ``radiance(s, t, u, v)`` in the camera frame
    (``uniform_radiance``, ``plane_radiance``).  ``stop``: a second aperture
    behind the main lens (``_passes_stop``), which the project's model lacks.
    """
    cam = _find_camera(scene, camera_name)
    if radiance is None:
        volume = np.asarray(volume, dtype=np.float64)

        def radiance(s, t, u, v):
            return camera_ray_radiance(scene, cam, volume, s, t, u, v)
    rng = np.random.default_rng(seed)
    kind = cam.get("kind", "single_lens")
    if kind in ("single_lens", "coded_mask"):
        acc, w, shape = _backward_single(cam, radiance, stop, samples_per_pixel, rng)
    elif kind == "plenoptic":
        acc, w, shape = _backward_plenoptic(cam, radiance, stop, samples_per_pixel, rng)
    else:
        raise ValueError(f"unknown camera kind {kind!r}")
    n_b = acc.shape[1]
    est = acc.mean(axis=1) * w
    se = acc.std(axis=1, ddof=1) / math.sqrt(n_b) * w
    return est.reshape(shape), se.reshape(shape)


def _detector(cam: dict):
    det = cam["detector"]
    cols, rows = (int(n) for n in det["pixels"])
    return cols, rows, float(det["pitch"])


def _detector_offset(cam: dict) -> tuple[float, float]:
    """(s, t) of the detector's centre: the detector may be shifted in its own plane off the
    optical axis (``detector.offset``: a single lens's principal point; plenoptic: the main
    lens's axis off the sensor's centre, the microlens array fixed to the sensor)."""
    s, t = cam["detector"].get("offset", (0.0, 0.0))
    return float(s), float(t)


def _backward_single(cam, radiance, stop, spp, rng):
    f = float(cam["lens"]["focal_length"])
    R = float(cam["lens"]["radius"])
    D = float(cam["detector"]["distance"])
    cols, rows, pitch = _detector(cam)
    n_b, m = _batch_layout(spp)
    n = m * m
    S, T = _pixel_centres(cols, rows, pitch)
    off_s, off_t = _detector_offset(cam)
    S, T = S + off_s, T + off_t
    n_pix = S.size
    acc = np.zeros((n_pix, n_b))
    chunk = max(1, _RAYS_PER_CHUNK // (n_b * n))
    for start in range(0, n_pix, chunk):
        sl = slice(start, min(n_pix, start + chunk))
        k = sl.stop - sl.start
        pp = _jittered(rng, (k, n_b), m)
        lp = _shuffle_last_but_one(rng, _jittered(rng, (k, n_b), m))
        disk = _concentric_disk(lp) * R
        sd = S[sl, None, None] + (pp[..., 0] - 0.5) * pitch
        td = T[sl, None, None] + (pp[..., 1] - 0.5) * pitch
        sL, tL = disk[..., 0], disk[..., 1]
        # slope behind the lens (travelling +z_c from lens to detector), then undo the lens
        u1, v1 = (sd - sL) / D, (td - tL) / D
        u, v = u1 + sL / f, v1 + tL / f
        hit = _passes_stop(stop, sL, tL, u1, v1)
        L = np.zeros(hit.shape)
        L[hit] = radiance(sL[hit], tL[hit], u[hit], v[hit])
        L *= _through_occluders(cam, sL, tL, u1, v1, u, v)
        acc[sl] = L.reshape(k, n_b, n).mean(axis=-1)
    w = pitch * pitch * math.pi * R * R / (D * D)
    return acc, w, (rows, cols)


def _plenoptic_optics(cam):
    f = float(cam["lens"]["focal_length"])
    R = float(cam["lens"]["radius"])
    r, p, fls, pattern, Dmm, Dmd = _mla_params(cam)
    return f, R, r, fls, Dmm, Dmd


def _image_radius(cam, f_mu):
    f, R, r, fls, Dmm, Dmd = _plenoptic_optics(cam)
    return r * np.abs(1.0 + Dmd / Dmm - Dmd / np.asarray(f_mu)) + R * Dmd / Dmm


def _plenoptic_pairs(cam):
    """(pixel index, lenslet centre s, t, focal) for every pair that can carry light."""
    f, R, r, fls, Dmm, Dmd = _plenoptic_optics(cam)
    cols, rows, pitch = _detector(cam)
    half = 0.5 * pitch
    rho_max = float(np.max(_image_radius(cam, fls)))
    det_half = max(cols, rows) * pitch / 2.0
    mag = 1.0 + Dmd / Dmm
    off_s, off_t = _detector_offset(cam)
    # a lenslet at c has its microimage about c * mag: those reaching the (shifted) sensor
    centres, focal = lenslet_centres(cam, (det_half + rho_max) / mag + r, (off_s / mag, off_t / mag))
    S, T = _pixel_centres(cols, rows, pitch)
    S, T = S + off_s, T + off_t
    s_first = off_s + (cols - 1) / 2.0 * pitch          # s of column 0 (columns run along -s)
    t_first = off_t - (rows - 1) / 2.0 * pitch          # t of row 0 (rows run along +t)
    pix, cs, ct, fs = [], [], [], []
    rho = _image_radius(cam, focal)
    for (c_s, c_t), f_mu, rh in zip(centres, focal, rho):
        gs, gt = c_s * mag, c_t * mag
        c0 = max(0, int(math.floor((s_first - (gs + rh + half)) / pitch)))
        c1 = min(cols - 1, int(math.ceil((s_first - (gs - rh - half)) / pitch)))
        r0 = max(0, int(math.floor((gt - rh - half - t_first) / pitch)))
        r1 = min(rows - 1, int(math.ceil((gt + rh + half - t_first) / pitch)))
        if c0 > c1 or r0 > r1:
            continue
        rr, cc = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
        idx = (rr * cols + cc).ravel()
        dx = np.maximum(np.abs(S[idx] - gs) - half, 0.0)
        dy = np.maximum(np.abs(T[idx] - gt) - half, 0.0)
        idx = idx[dx * dx + dy * dy <= (rh * (1 + 1e-9) + 1e-12) ** 2]
        pix.append(idx)
        cs.append(np.full(idx.size, c_s))
        ct.append(np.full(idx.size, c_t))
        fs.append(np.full(idx.size, f_mu))
    if not pix:
        return (np.zeros(0, np.int64),) + (np.zeros(0),) * 3
    return np.concatenate(pix), np.concatenate(cs), np.concatenate(ct), np.concatenate(fs)


def _backward_plenoptic(cam, radiance, stop, spp, rng):
    f, R, r, fls, Dmm, Dmd = _plenoptic_optics(cam)
    cols, rows, pitch = _detector(cam)
    n_b, m = _batch_layout(spp)
    n = m * m
    S, T = _pixel_centres(cols, rows, pitch)
    off_s, off_t = _detector_offset(cam)
    S, T = S + off_s, T + off_t
    pix, pcs, pct, pf = _plenoptic_pairs(cam)
    acc = np.zeros((S.size, n_b))
    chunk = max(1, _RAYS_PER_CHUNK // (n_b * n))
    for start in range(0, pix.size, chunk):
        sl = slice(start, min(pix.size, start + chunk))
        k = sl.stop - sl.start
        pp = _jittered(rng, (k, n_b), m)
        lp = _shuffle_last_but_one(rng, _jittered(rng, (k, n_b), m))
        disk = _concentric_disk(lp) * r
        c_s, c_t, f_mu = pcs[sl, None, None], pct[sl, None, None], pf[sl, None, None]
        sd = S[pix[sl], None, None] + (pp[..., 0] - 0.5) * pitch
        td = T[pix[sl], None, None] + (pp[..., 1] - 0.5) * pitch
        sm = c_s + disk[..., 0]
        tm = c_t + disk[..., 1]
        # behind the lenslet, toward the detector
        u2 = (sd - sm) / Dmd
        v2 = (td - tm) / Dmd
        # undo the lenslet
        u1 = u2 + (sm - c_s) / f_mu
        v1 = v2 + (tm - c_t) / f_mu
        # back to the main lens plane
        sL = sm - Dmm * u1
        tL = tm - Dmm * v1
        hit = (sL * sL + tL * tL <= R * R) & _passes_stop(stop, sL, tL, u1, v1)
        # undo the main lens
        u0 = u1 + sL / f
        v0 = v1 + tL / f
        L = np.zeros(hit.shape)
        if np.any(hit):
            L[hit] = radiance(sL[hit], tL[hit], u0[hit], v0[hit])
        L *= _through_occluders(cam, sL, tL, u1, v1, u0, v0)
        np.add.at(acc, pix[sl], L.reshape(k, n_b, n).mean(axis=-1))
    w = pitch * pitch * math.pi * r * r / (Dmd * Dmd)
    return acc, w, (rows, cols)


# --------------------------------------------------------------------------
# forward renderer (cross-check)
# --------------------------------------------------------------------------

def render_forward(scene: dict, camera_name: str, volume, n_rays: int, seed: int,
                   n_batches: int = 8):
    """Forward-traced image (rows, cols) and standard error, for cross-checks."""
    cam = _find_camera(scene, camera_name)
    volume = np.asarray(volume, dtype=np.float64)
    rng = np.random.default_rng(seed)
    kind = cam.get("kind", "single_lens")
    f = float(cam["lens"]["focal_length"])
    R = float(cam["lens"]["radius"])
    cols, rows, pitch = _detector(cam)
    Hs, Ht = cols * pitch / 2.0, rows * pitch / 2.0
    if kind == "single_lens":
        D = float(cam["detector"]["distance"])
        spread = R * abs(1.0 - D / f) + max(map(abs, _detector_offset(cam)))
        us = (Hs + spread) / D
        vs = (Ht + spread) / D
    elif kind == "plenoptic":
        _, _, r, fls, Dmm, Dmd = _plenoptic_optics(cam)
        rho = float(np.max(_image_radius(cam, fls)))
        spread = R * abs(1.0 - Dmm / f) + max(map(abs, _detector_offset(cam)))
        us = (Hs + rho + r + spread) / Dmm
        vs = (Ht + rho + r + spread) / Dmm
    else:
        raise ValueError(f"unknown camera kind {kind!r}")
    per_batch = max(1, int(n_rays) // n_batches)
    acc = np.zeros((n_batches, rows * cols))
    for b in range(n_batches):
        done = 0
        while done < per_batch:
            k = min(_RAYS_PER_CHUNK, per_batch - done)
            done += k
            disk = _uniform_disk(rng, k) * R
            sL, tL = disk[:, 0], disk[:, 1]
            u = (2.0 * rng.random(k) - 1.0) * us
            v = (2.0 * rng.random(k) - 1.0) * vs
            u1 = u - sL / f
            v1 = v - tL / f
            if kind == "single_lens":
                sd = sL + D * u1
                td = tL + D * v1
                ok = np.ones(k, dtype=bool)
            else:
                sm = sL + Dmm * u1
                tm = tL + Dmm * v1
                cs, ct, fm, ok = _nearest_lenslet(cam, sm, tm)
                u2 = u1 - (sm - cs) / fm
                v2 = v1 - (tm - ct) / fm
                sd = sm + Dmd * u2
                td = tm + Dmd * v2
            off_s, off_t = _detector_offset(cam)
            rr, c = _pixel_of(sd - off_s, td - off_t, cols, rows, pitch)
            ok &= (c >= 0) & (c < cols) & (rr >= 0) & (rr < rows)
            if not np.any(ok):
                continue
            L = camera_ray_radiance(scene, cam, volume, sL[ok], tL[ok], u[ok], v[ok])
            lin = (rr[ok] * cols + c[ok]).astype(np.int64)
            acc[b] += np.bincount(lin, weights=L, minlength=rows * cols)
    w = math.pi * R * R * (2 * us) * (2 * vs) / per_batch
    est = acc.mean(axis=0) * w
    se = acc.std(axis=0, ddof=1) / math.sqrt(n_batches) * w
    return est.reshape(rows, cols), se.reshape(rows, cols)


# --------------------------------------------------------------------------
# error measures
# --------------------------------------------------------------------------

def nsd(y_model, y_ref) -> float:
    """Normalized squared difference ||y_model - y_ref||² / ||y_ref||²."""
    y_model = np.asarray(y_model, dtype=np.float64)
    y_ref = np.asarray(y_ref, dtype=np.float64)
    return float(np.sum((y_model - y_ref) ** 2) / np.sum(y_ref ** 2))


def noise_floor(y_ref, stderr) -> float:
    """Expected NSD of a perfect model against this MC image: sum(se²)/sum(y²)."""
    return float(np.sum(np.asarray(stderr) ** 2) / np.sum(np.asarray(y_ref) ** 2))
