"""Calibration of cameras from images: poses from a target, a plenoptic camera's microlens
array from a white image, poses refined from the flame itself.

    target.py     the calibration target's file (checkerboard or ChArUco board and its poses)
    poses.py      camera poses (and intrinsics) from images of the target, with uncertainties
    microlens.py  a microlens array's pitch, rotation and offset from a white image
    refine.py     poses refined so that a reconstruction fits the flame images best
"""
