"""What the cameras recorded, how much it can be trusted, and how good a result is.

    images.py   measured images: reading, dark and white frames, Bayer, bit depth, weights
    noise.py    the noise model of an image and the pixel weights it gives
    support.py  which voxels the solver may make non-zero (from the light, or a file)
    metrics.py  quality of a reconstruction against a known volume; widths of profiles
"""
