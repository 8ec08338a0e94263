"""What the cameras recorded, how much it can be trusted, and how good a result is.

    image_files.py  image files read as recorded: where, channel, bit depth, orientation; MeasurementError
    raw.py          Bayer mosaics; dark and white frames: hot, dead, vignetted pixels, the flat field
    weights.py      weight images read and checked; per-camera inverse-variance weights
    images.py       each camera's image validated into a CameraMeasurement (prepare, load_measurements)
    noise.py        the noise model of an image and the pixel weights it gives
    support.py      which voxels the solver may make non-zero (from the light, or a file)
    metrics.py      quality of a reconstruction against a known volume; widths of profiles
"""
