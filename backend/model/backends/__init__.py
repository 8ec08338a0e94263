"""The back-ends that evaluate a camera's plan (``system.SystemModel`` chooses).

    reference.py      float64 numpy: the oracle the others are tested against
    opencl.py         OpenCL devices: probing, choice, context and queue, the kernels' source
    opencl_stages.py  float32 OpenCL kernels of the camera stages and the volume resampling
    assembled/        each camera's sparse system matrix: built, cached on disk, applied on
                      the host or the device, and the choice between it and matrix-free
"""
