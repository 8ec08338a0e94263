"""Files in and out: images, volumes and the output folders written as whole sets.

    io.py          images through OpenImageIO (EXR, TIFF, PNG), volumes as .npy or OpenVDB
    output_set.py  staging, check, commit journal with roll-back, and the lock of an output folder
    outputs.py     a reconstruction's files (volume, report, figures) as one set
"""
