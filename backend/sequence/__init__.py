"""Image sequences: every frame reconstructed, in parallel on Dask.

    run.py  frames found and checked, tasks on a local cluster or a scheduler, whole sets per frame
"""
