"""The assembled back-end: each camera's sparse system matrix, applied by sparse products.

    threads.py     the host's threads for the assembly and the products
    matrices.py    the matrix built from the plan's footprint tables (``assemble``)
    cache.py       matrices kept on disk under a fingerprint and in this process
    products.py    the matrix applied on the host's cores or on an OpenCL device
    estimates.py   a matrix's non-zeros and build memory, and a matrix-free product's work
    choice.py      matrix-free or assembled per camera, from the estimates and device rates
"""
