"""The calibration board's corners in camera images: reading a camera's image of the target,
and finding the corners to sub-pixel accuracy with OpenCV (checkerboard or ChArUco board).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.cameras import SingleLensCamera
from .pose_geometry import CalibrationError, opencv, project
from .target import MIN_CORNERS, Target

# -- corners ---------------------------------------------------------------------------------

@dataclass
class Detection:
    """The corners of the board found in one camera's image of one pose."""
    camera: str
    source: str                          # the image file
    image: np.ndarray                    # the 8-bit grey picture searched (upright)
    pixels: np.ndarray                   # (N, 2) column, row (sub-pixel)
    board_xy: np.ndarray                 # (N, 2) board coordinates (mm) of the same corners
    method: str = ""
    spacing: float = 0.0                 # checkerboard: the corners' spacing (px, the shorter way)

    @property
    def count(self) -> int:
        return int(len(self.pixels))


def read_grey(path: Path) -> np.ndarray:
    """(rows, cols) float32 of an image file: the mean of its colour channels (alpha is
    never read)."""
    from ..files.io import FileFormatError, _oiio, _reason, library_stderr, open_image
    path, inp = open_image(path)
    try:
        spec = inp.spec()
        with library_stderr() as printed:
            data = inp.read_image(0, 0, 0, spec.nchannels, "float")
        failed = data is None or inp.has_error        # a truncated TIFF reads garbage with the error set
        reason = _reason(inp.geterror(), _oiio().geterror(), *printed) if failed else ""
    finally:
        inp.close()
    if failed:
        raise FileFormatError(f"{path}: truncated or damaged: its pixels cannot be read"
                              + (f" ({reason})" if reason else "") + "; write or copy the file again, whole")
    data = np.asarray(data, np.float32)
    if data.ndim == 2:
        return data
    colour = [i for i in range(data.shape[2]) if i != spec.alpha_channel] or [0]
    return data[:, :, colour].mean(axis=2)


def to_grey8(image: np.ndarray) -> np.ndarray:
    """An 8-bit picture of any image (float, any units): its 0.5-99.5 % range stretched."""
    a = np.asarray(image, np.float64)
    finite = np.isfinite(a)
    if not finite.any():
        return np.zeros(a.shape, np.uint8)
    lo, hi = np.percentile(a[finite], [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1.0
    return np.clip(np.where(finite, (a - lo) / (hi - lo), 0) * 255 + 0.5, 0, 255).astype(np.uint8)


def _board_symmetries(nx: int, ny: int):
    """Index permutations of the (ny, nx) corner grid that map the grid onto itself: a
    checkerboard's corners carry no label, so OpenCV's first corner may be any end."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    out = [idx, idx[::-1, :], idx[:, ::-1], idx[::-1, ::-1]]
    if nx == ny:
        out += [a.T for a in out]
    return [a.ravel() for a in out]


def _grid_spacing(px: np.ndarray, nx: int, ny: int) -> float:
    """The median distance between neighbouring corners (px) along the board's x or y,
    whichever is shorter (a tilted board is foreshortened one way)."""
    g = px.reshape(ny, nx, 2)
    along = [np.linalg.norm(np.diff(g, axis=a), axis=-1) for a in (1, 0)]
    return float(min(np.median(d) for d in along if d.size))


def subpixel_corners(cv2, grey: np.ndarray, corners: np.ndarray, spacing: float) -> np.ndarray:
    # the window reaches 0.4 of the way to the next corner: wider catches a corner several
    # pixels off (cornerSubPix returns its start when the saddle lies outside the window)
    half = int(max(2, min(15, round(spacing * 0.4))))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    c = np.ascontiguousarray(corners.reshape(-1, 1, 2), np.float32)
    return cv2.cornerSubPix(grey, c, (half, half), (-1, -1), crit).reshape(-1, 2).astype(np.float64)


def detect_corners(grey: np.ndarray, target: Target, camera: str, source: str,
                   expected: np.ndarray | None = None) -> Detection:
    """The board's corners in an 8-bit picture, sub-pixel.  Checkerboard: OpenCV's
    ``findChessboardCornersSB`` (else ``findChessboardCorners``), refined by ``cornerSubPix``;
    ``expected`` (the nominal pose's pixels of ``target.board_corners()``) picks which end of
    the unlabelled grid is which.  ChArUco: ``CharucoDetector`` (corners by id)."""
    cv2 = opencv()
    if target.kind == "charuco":
        return _detect_charuco(cv2, grey, target, camera, source)
    nx, ny = target.inner_corners
    ok, corners = cv2.findChessboardCornersSB(grey, (nx, ny), cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
                                              | cv2.CALIB_CB_ACCURACY)
    method = "findChessboardCornersSB + cornerSubPix"
    if not ok:
        ok, corners = cv2.findChessboardCorners(grey, (nx, ny), cv2.CALIB_CB_ADAPTIVE_THRESH
                                                | cv2.CALIB_CB_NORMALIZE_IMAGE)
        method = "findChessboardCorners + cornerSubPix"
    if not ok or corners is None:
        raise CalibrationError(f"camera {camera!r}: the checkerboard ({nx} x {ny} inner corners, target squares = "
                               f"{list(target.squares)}) was not found in {source}; the whole board must be in view, "
                               f"lit evenly and in focus, and [target] squares must count the board's squares")
    px = corners.reshape(-1, 2).astype(np.float64)
    spacing = _grid_spacing(px, nx, ny)
    px = subpixel_corners(cv2, grey, px, spacing)
    board = target.board_corners()
    if expected is not None:
        best = min(_board_symmetries(nx, ny), key=lambda perm: float(np.sum((px[perm] - expected) ** 2)))
        px = px[best]
    return Detection(camera, source, grey, px, board, method, spacing)


def charuco_board(target: Target):
    """OpenCV's ``CharucoBoard`` of a ChArUco target."""
    cv2 = opencv()
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(target.dictionary)))
    return cv2.aruco.CharucoBoard(tuple(target.squares), target.square_size, target.marker_size, d)


def _detect_charuco(cv2, grey, target: Target, camera: str, source: str) -> Detection:
    board = charuco_board(target)
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    n = 0 if ids is None else len(ids)
    if n == 0:
        markers = 0 if marker_ids is None else len(marker_ids)
        raise CalibrationError(f"camera {camera!r}: the ChArUco board ({target.dictionary}, squares = "
                               f"{list(target.squares)}) was not found in {source} ({markers} markers seen); the "
                               f"board must be in view, lit evenly and in focus, and the target file must name its "
                               f"dictionary and squares")
    if n < MIN_CORNERS:
        raise CalibrationError(f"camera {camera!r}: only {n} corners of the ChArUco board found in {source}; a pose "
                               f"needs at least {MIN_CORNERS}: bring more of the board into view")
    ids = ids.ravel()
    obj = board.getChessboardCorners()[ids, :2].astype(np.float64)
    # the detector's own sub-pixel corners (cornerSubPix here is pulled off by the markers' edges)
    px = corners.reshape(-1, 2).astype(np.float64)
    # OpenCV's board frame: origin at the board's corner, y down the printed rows; ours: from the centre
    board_xy = obj - np.asarray(target.size) / 2
    return Detection(camera, source, grey, px, board_xy, "CharucoDetector")


# -- a camera's image of the target --------------------------------------------------------------

def camera_image(scene, name: str, folder: Path, what: str) -> tuple[np.ndarray, Path]:
    """The upright float image of camera ``name`` in ``folder`` (checked against its detector)."""
    from ..measurements.image_files import find_image, to_upright
    if not Path(folder).is_dir():
        raise CalibrationError(f"{what} {str(folder)!r}: not a folder of <camera>.png|tif|exr images")
    path = find_image(folder, name)
    if path is None:
        raise CalibrationError(f"camera {name!r}: no image of the target in {folder} (expected {name}.png, "
                               f"{name}.tif or {name}.exr)")
    img = read_grey(path)
    meas = scene.measurements.get(name)
    orientation = meas.orientation if meas is not None else "upright"
    cam = scene.camera(name)
    cols, rows = cam.pixels
    expected = (cols, rows) if orientation == "transpose" else (rows, cols)     # the file's (rows, cols)
    if img.shape != expected:
        raise CalibrationError(f"camera {name!r}: {path} is {img.shape[1]} x {img.shape[0]} pixels, but the scene's "
                               f"detector has pixels = [{cols}, {rows}] (columns, rows); give this camera's own "
                               f"image or fix [camera.detector] pixels")
    return np.ascontiguousarray(to_upright(img, orientation)), path


def detect_in_folder(scene, name: str, folder: Path, target: Target, cam: SingleLensCamera, what: str,
                     use_nominal: bool) -> Detection:
    """The board's corners in camera ``name``'s image in ``folder``; ``use_nominal``: the nominal
    pose's pixels of the corners pick which end of a checkerboard is which."""
    img, path = camera_image(scene, name, folder, what)
    expected = project(cam, target.to_world(target.board_corners())) if use_nominal else None
    return detect_corners(to_grey8(img), target, name, str(path), expected)
