"""Quality measures."""
import numpy as np
import pytest

from flame_tomography.backend.measurements.metrics import dice, fwhm


def test_quality_measures():
    t = np.zeros((10, 10, 10))
    t[3:7, 3:7, 3:7] = 1
    assert dice(t, t) == 1.0
    s = np.roll(t, 2, axis=0)
    assert dice(s, t) == pytest.approx(0.5)
    p = np.exp(-0.5 * ((np.arange(41) - 20) / 3.0) ** 2)
    assert fwhm(p, 0.5) == pytest.approx(2.3548 * 3.0 * 0.5, rel=0.01)


def test_sum_ratio_and_quality_keys():
    from flame_tomography.backend.measurements.metrics import quality, sum_ratio
    t = np.zeros((6, 6, 6))
    t[1:4, 2:5, 2:4] = 2.0
    assert sum_ratio(0.5 * t, t) == pytest.approx(0.5)
    q = quality(np.roll(t, 1, axis=2), t)
    assert q["sum_ratio"] == pytest.approx(1.0) and q["dice_40"] == pytest.approx(0.5)
    assert set(q) == {"relative_l2", "dice_40", "correlation", "sum_ratio"}
