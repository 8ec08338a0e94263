"""Lengths: the model works in millimetres, Blender in scene units.

One Blender unit is ``unit_settings.scale_length`` metres, so a length of
``L`` mm is ``L / (1000 * scale_length)`` Blender units: in a default scene a
100 mm volume is a 0.1 unit box; with a scale of 0.001 (a millimetre scene)
it is 100 units.
"""
from __future__ import annotations


def mm_per_unit(scene) -> float:
    """Millimetres per Blender unit in ``scene``."""
    scale = float(scene.unit_settings.scale_length)
    return 1000.0 * (scale if scale > 0 else 1.0)


def to_units(scene, mm):
    """Millimetres (a number or a sequence) to Blender units."""
    k = 1.0 / mm_per_unit(scene)
    if isinstance(mm, (int, float)):
        return mm * k
    return type(mm)(v * k for v in mm) if isinstance(mm, tuple) else [v * k for v in mm]


def to_mm(scene, units):
    """Blender units (a number or a sequence) to millimetres."""
    k = mm_per_unit(scene)
    if isinstance(units, (int, float)):
        return units * k
    return [v * k for v in units]


def tidy(value: float) -> float:
    """A float read back from Blender's single-precision storage, rounded to the 7
    significant digits it holds (0.004999999888 -> 0.005), so exported scene files
    carry the numbers the user typed."""
    v = float(value)
    return float(f"{v:.7g}") if v != 0.0 else 0.0
