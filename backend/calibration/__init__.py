"""Calibration of cameras from images: poses from a target, a plenoptic camera's microlens
array from a white image, poses refined from the flame itself.

Camera poses from a target (``calibrate-cameras``), each module importing only those above it::

    target.py              the calibration target's file (checkerboard or ChArUco board and its poses)
    pose_geometry.py       the camera as OpenCV sees it (K, its frame); pose changes and angles
    corners.py             a camera's image of the target, and the board's corners found in it
    camera_calibration.py  what one camera's calibration found, and its part of the report
    uncertainty.py         the standard deviations of a fitted pose
    plausibility.py        what a calibrated pose must be to be the camera's (checked before any image too)
    plenoptic_poses.py     a plenoptic camera's pose from a refocused image of the board
    output_files.py        a calibration's output set: the new scene file and its report folder
    poses.py               calibrate_cameras (single-lens: solvePnP, calibrateCamera), its result and its writing

A microlens array from a white image (``calibrate``)::

    lattice.py             the microimage lattice: its geometry, finding microimages, the fit
    lenslet_types.py       which lattice sites carry which focal length
    array_distance.py      the main lens-array distance from a target image
    microlens.py           calibrate_white: the steps in order, and its writing

Poses refined from the flame images (``calibrate-cameras --refine-from-flame``)::

    refine.py              poses refined so that a reconstruction fits the flame images best
"""
