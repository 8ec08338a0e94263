"""Designing a camera set-up before the experiment.

    resolution.py  coverage and the predicted resolution (local impulse responses) of a set-up
    widths.py      the widths of a response's profile through its peak (FWHM, equivalent width)
    placement.py   where to put some of the cameras: a search over a ring or a sphere cap
"""
