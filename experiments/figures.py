"""Matplotlib for the experiments' figures, without a display."""
from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` on the Agg back-end (figures are written to files only)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt
