"""The camera model: how light from the voxel volume reaches each camera's pixels (paper
§II-§III), and its adjoint.  Knows cameras and grids, never scene files.

    optics.py      paraxial ray optics (Table I), one transverse axis at a time
    lightfield.py  light fields: pixel grids on a plane, the angular grid and its cells
    transport.py   light transport between two planes for every angular cell
    rotation.py    resampling the volume into a camera's frame (eq. 19-23)
    volume.py      the voxel grid (pillbox voxels, eq. 16), volume files placed on it, phantoms
    cameras.py     single-lens and plenoptic cameras as compositions of transport steps
    operators.py   linear operators that compose and check shapes
    system.py      one camera's system model: volume -> image and back, on a chosen back-end
    resources.py   memory and time a model will need, estimated before anything is built
    imaging.py     one camera's simulated image: the forward model, photon and read noise
    errors.py      ``SceneError``, which the model's checks and every layer above raise
    backends/      the evaluations: float64 reference, OpenCL, assembled sparse matrices (assembled/)
"""
