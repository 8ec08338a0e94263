"""Images of a calibration board by the tests' own ray caster (not the project's model).

Re-derived from the conventions of docs/model.md and sharing no code with ``flame_tomography``:
for each pixel of a camera at a given (true) pose, rays from ``ss x ss`` points spread over
the pixel go through the lens centre (the chief rays of the thin lens: the picture of a
pinhole, what an in-focus board gives and the centre of any blur disk), meet the board's
plane, and pick up the board's colour there; the pixel is their mean, plus a little noise.

Upright images (docs/model.md "Images"): pixel (r, c) has its centre at
``s = off_s + ((cols - 1)/2 - c) pitch``, ``t = off_t + (r - (rows - 1)/2) pitch`` on the
detector at ``z_c = +D`` behind the lens; camera frame ``forward = look_at - position``,
``x_c = forward x up``, ``y_c = x_c x forward``, ``z_c = -forward``.  With ``k1`` the
picture gets OpenCV's radial distortion ``x_d = x_u (1 + k1 r_u^2)`` of the normalized
coordinates ``x_u = X/Z`` (a lens the paraxial model does not have).
"""
from __future__ import annotations

import numpy as np

WHITE, BLACK, BACKGROUND = 0.9, 0.08, 0.45


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def camera_axes(position, look_at, up):
    fwd = _unit(np.subtract(look_at, position))
    right = _unit(np.cross(fwd, up))
    return right, np.cross(right, fwd), -fwd


def board_colour(X, Y, board: dict, texture=None):
    """Reflectance at board coordinates (mm from the centre along its x and y): squares
    ``(i, j)`` from the -x, -y corner dark when i + j is even, a white margin of one square,
    grey beyond; ``texture`` (an 8-bit image covering the squares, row 0 at -y): its pixels."""
    nx, ny = board["squares"]
    sq = board["square_size"]
    u = X / sq + nx / 2.0
    v = Y / sq + ny / 2.0
    inside = (u >= 0) & (u < nx) & (v >= 0) & (v < ny)
    margin = (u >= -1) & (u < nx + 1) & (v >= -1) & (v < ny + 1)
    out = np.where(margin, WHITE, BACKGROUND)
    if texture is None:
        dark = (np.floor(u) + np.floor(v)) % 2 == 0
        sq_val = np.where(dark, BLACK, WHITE)
    else:
        h, w = texture.shape
        col = np.clip((u / nx * w).astype(np.int64), 0, w - 1)
        row = np.clip((v / ny * h).astype(np.int64), 0, h - 1)
        sq_val = BLACK + (WHITE - BLACK) * texture[row, col] / 255.0
    return np.where(inside, sq_val, out)


def render_board(camera: dict, board: dict, ss: int = 4, noise: float = 0.01, seed: int = 0, k1: float = 0.0,
                 texture=None, scale: float = 1000.0) -> np.ndarray:
    """(rows, cols) float32 picture of ``board`` (``center``, ``x_axis``, ``y_axis``,
    ``squares``, ``square_size``) by ``camera`` (a scene-file camera dict, single lens; its
    ``detector.offset`` shifts the detector), in arbitrary units (``scale``)."""
    det = camera["detector"]
    cols, rows = det["pixels"]
    p, D = float(det["pitch"]), float(det["distance"])
    off_s, off_t = det.get("offset", (0.0, 0.0))
    right, up, back = camera_axes(camera["position"], camera["look_at"], camera["up"])
    pos = np.asarray(camera["position"], float)
    c0 = np.asarray(board["center"], float)
    bx, by = _unit(board["x_axis"]), _unit(board["y_axis"])
    n = np.cross(bx, by)
    img = np.zeros((rows, cols))
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    cc = np.arange(cols)
    for r in range(rows):
        acc = np.zeros(cols)
        for a in sub:
            for b in sub:
                s = off_s + ((cols - 1) / 2.0 - (cc + a)) * p
                t = off_t + (r + b - (rows - 1) / 2.0) * p
                # the chief ray through the lens centre, back into the scene: direction -(s, t, D)
                xd, yd = -s / D, -t / D              # normalized coordinates: x_c/(-z_c), y_c/(-z_c)
                if k1:
                    # OpenCV's frame has y down: its (x, y) = (xd, -yd); r² is the same
                    xu, yu = xd.copy(), np.full_like(xd, yd)
                    for _ in range(20):
                        f = 1.0 + k1 * (xu * xu + yu * yu)
                        xu, yu = xd / f, yd / f
                    xd_, yd_ = xu, yu
                else:
                    xd_, yd_ = xd, np.full_like(xd, yd)
                d = xd_[:, None] * right + yd_[:, None] * up - back
                lam = ((c0 - pos) @ n) / (d @ n)
                hit = pos + lam[:, None] * d
                X = (hit - c0) @ bx
                Y = (hit - c0) @ by
                acc += np.where(lam > 0, board_colour(X, Y, board, texture), BACKGROUND)
        img[r] = acc / (ss * ss)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, noise, img.shape)
    return (img * scale).astype(np.float32)


def tilted_board(center, squares, square_size, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> dict:
    """A board with its printed side toward the cameras (at -z) turned by yaw
    (about y), pitch (about x) and roll (about its normal), degrees."""
    def rot(axis, deg):
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        k = np.asarray(axis, float)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + s * K + (1 - c) * K @ K
    R = rot([0, 1, 0], yaw_deg) @ rot([1, 0, 0], pitch_deg) @ rot([0, 0, 1], roll_deg)
    # x right, y down as the cameras at -z (looking along +z, up +y: their right is -x) see the
    # printed side; x × y then points away from them, into the board
    x_axis, y_axis = R @ [-1.0, 0.0, 0.0], R @ [0.0, -1.0, 0.0]
    return {"center": list(map(float, center)), "x_axis": [float(v) for v in x_axis],
            "y_axis": [float(v) for v in y_axis], "squares": list(squares), "square_size": float(square_size)}
