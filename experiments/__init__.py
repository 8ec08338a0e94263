"""Experiments and benchmarks over the backend: the demo (``demo.py``), the paper's studies
(``studies.py``) and the timing benchmarks (``bench.py``).

The ``flame-tomography demo``, ``study`` and ``bench`` commands import them when they run;
the library (``backend/``) imports none of them, and the Blender extension zip leaves this
folder out.
"""
