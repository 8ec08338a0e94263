"""Experiments and benchmarks over the backend: the demo (``demo.py``), the paper's studies
(``studies.py``), the design prediction's validation (``design_study.py``), what caps the
quality on independent data (``quality_study.py``), the images they reconstruct (``recorded.py``)
and the timing benchmarks (``bench.py``, ``bench_sequence.py``).

The ``flame-tomography demo``, ``study`` and ``bench`` commands import them when they run;
the library (``backend/``) imports none of them, they import nothing from ``backend/cli``, and
the Blender extension zip leaves this folder out.
"""
